"""The robust tuning objective: training and held-out trials that also carry model uncertainty and latency.

Gains tuned on the nominal model alone trade away every margin the loss does not see (a weakly damped
attitude loop that fails at a one-period delay). With `RobustConfig` (the tuning default; `--robust off`
restores the nominal objective) every trial of the chosen experiment additionally gets, per env:

* model uncertainty: the controller's reference model × (1 + U(−r, r)) per parameter, r = `uncertainty_range`
  (0.1: the `uncertainty` experiment's normal mode; the same `UncertaintyScenario` draw, applied on top of
  the experiment's own reference model);
* actuation latency: an integer number of control periods uniform over {0, …, `max_latency_steps`} (default
  5: 0–0.05 s at 100 Hz, i.e. 0 to 2.5 × the `latency` experiment's 0.02 s, up to the delay-margin goal of
  0.05 s), added to the experiment's own latency;
* rotor effectiveness: each rotor's thrust and drag torque of the true vehicle × (1 + U(−d, d)), d =
  `rotor_eff_range` (default 0.15, half the `rotoreff` experiment's normal-mode 0.3), on top of the
  experiment's own vehicle: the unequal rotors put a steady moment on the vehicle that the controller's
  nominal model does not know of, so gains with too little attitude stiffness to hold it lose;

and the loss weights the heading error by `heading_weight` (m²/rad²). The draws come from their own seed
streams ("robust-train" with the iteration index, "robust-heldout"; `diffquad.optim.streams.stream_seed`),
so the experiment's trials are exactly those of the nominal objective, with the perturbations on top.

Latency curriculum (`latency_curriculum`, default on; `LatencyCurriculum`): a controller whose start cannot fly
the drawn latency loses nearly every trial, and the capped loss gives lost trials no gradient. So the drawn
range is a level n ∈ {0, …, N}: each trial's latency is ⌊k (n + 1) / (N + 1)⌋ periods for its draw k uniform
over {0, …, N} (n = N: the draw itself). A level is flown when at least `CURRICULUM_SUCCESS` of the held-out
trials keep their position error below e_th, the delay-margin test's threshold (the setting's: 1 m in
`paper`), so the level reached is the tuning's own measure of the delay the gains tolerate. The search
(`diffquad.optim.methods.search`) starts at the widest level the starting gains fly and widens by one level,
at every held-out checkpoint, while the current gains fly the current level (falling back for good to the
last level flown when a widened one is not flown at a checkpoint and its share of trials within e_th has not
risen since the previous one). A start that flies the full range
(geo's `paper` gains) tunes on exactly the draws it would without the curriculum.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.evaluation.harness import Trials
from diffquad.scenarios import ScenarioSample, UncertaintySample, make_scenario
from diffquad.optim.rollout import LossConfig
from diffquad.optim.streams import TrialStream, stream_seed

#: heading weight of the robust objective (m²/rad²): at the goal (RMSE ≈ 0.015 m, heading ≈ 0.35°) the
#: position term (≈ 2.3e-4 m²) and the heading term (4 · 0.0061² ≈ 1.5e-4) are of the same size
ROBUST_HEADING_WEIGHT = 4.0
#: share of the held-out trials that must keep their position error below the setting's delay-margin
#: threshold e_th for the latency curriculum to count a level as flown (3 of 64 trials may exceed it)
CURRICULUM_SUCCESS = 0.95


@dataclass(frozen=True)
class RobustConfig:
    """Per-env perturbations of the robust objective (module docstring): reference-model factors in
    1 ± `uncertainty_range`, latency uniform over {0, …, `max_latency_steps`} control periods;
    `heading_weight` (m²/rad²) of the loss; `latency_curriculum`: the latency range widens from what the
    start flies (module docstring)."""

    uncertainty_range: float = 0.1
    max_latency_steps: int = 5
    heading_weight: float = ROBUST_HEADING_WEIGHT
    rotor_eff_range: float = 0.15
    latency_curriculum: bool = True
    nominal_share: float = 0.0

    def __post_init__(self) -> None:
        r = self.uncertainty_range
        if not (isinstance(r, (int, float)) and math.isfinite(r) and 0 <= r < 1):
            raise ValueError(f"uncertainty_range must be a number in [0, 1), got {r!r}")
        n = self.max_latency_steps
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"max_latency_steps must be an integer ≥ 0, got {n!r}")
        h = self.heading_weight
        if not (isinstance(h, (int, float)) and math.isfinite(h) and h >= 0):
            raise ValueError(f"heading_weight must be a finite number ≥ 0, got {h!r}")
        d = self.rotor_eff_range
        if not (isinstance(d, (int, float)) and math.isfinite(d) and 0 <= d < 1):
            raise ValueError(f"rotor_eff_range must be a number in [0, 1), got {d!r}")
        s = self.nominal_share
        if not (isinstance(s, (int, float)) and math.isfinite(s) and 0 <= s < 1):
            raise ValueError(f"nominal_share must be a number in [0, 1), got {s!r}")
        if not isinstance(self.latency_curriculum, bool):
            raise ValueError(f"latency_curriculum must be True or False, got {self.latency_curriculum!r}")

    def describe(self, dt: float) -> dict[str, Any]:
        """JSON-able description (latency also in seconds at control period dt s)."""
        return {"uncertainty_range": self.uncertainty_range, "max_latency_steps": self.max_latency_steps,
                "max_latency_s": round(self.max_latency_steps * dt, 12), "rotor_eff_range": self.rotor_eff_range,
                "heading_weight": self.heading_weight, "latency_curriculum": self.latency_curriculum,
                "curriculum_flown_share": CURRICULUM_SUCCESS if self.latency_curriculum else None,
                "nominal_share": self.nominal_share}


@dataclass(eq=False)
class RobustSample(ScenarioSample):
    """An experiment's draw `base` with `extra_latency` [B] control periods (int64) added to its latency, its
    reference model perturbed by `uncertainty` (reference / true factors) and its true vehicle's rotor
    effectiveness × `rotor_eff` [B, 4] (None: unchanged). `latency_ring`: the latency ring length − 1 its
    flights use (`diffquad.optim.rollout.flight_sim`): the largest latency of the full range, whatever the
    curriculum level, so every level flies the same compiled graphs."""

    base: ScenarioSample
    uncertainty: UncertaintySample
    extra_latency: Tensor
    rotor_eff: Tensor | None = None
    latency_ring: int | None = None
    nominal: Tensor | None = None

    def true_params(self, nominal: QuadParams) -> QuadParams:
        return scale_rotors(self.base.true_params(nominal), self.rotor_eff)

    def reference_params(self, nominal: QuadParams) -> QuadParams:
        return self.uncertainty.reference_params(self.base.reference_params(nominal))

    def disturbances(self, nominal: QuadParams, dt: float) -> Disturbances:
        d = self.base.disturbances(nominal, dt)
        extra = self.extra_latency.to(nominal.device)
        lat = extra if d.latency_steps is None else d.latency_steps + extra
        return dataclasses.replace(d, latency_steps=lat)

    def describe(self) -> dict[str, Tensor]:
        out = dict(self.base.describe())
        out.update({f"robust_{k}": v for k, v in self.uncertainty.describe().items() if k != "c"})
        out["robust_latency_steps"] = self.extra_latency
        if self.rotor_eff is not None:
            out["robust_rotor_eff"] = self.rotor_eff
        return out


def scale_rotors(p: QuadParams, k: Tensor | None) -> QuadParams:
    """`p` with each rotor's effectiveness × k [B, 4] (None: `p` itself)."""
    return p if k is None else p.replace(motor_eff=p.motor_eff * k.to(p.device, p.dtype))


def perturb(trials: Trials, cfg: RobustConfig, seed: int, level: int | None = None) -> Trials:
    """`trials` with the robust perturbations of `cfg` drawn from `seed` (the experiment's own draw, the
    trajectories and the true vehicles but for their rotors' effectiveness unchanged); `level`: the latency
    curriculum's level n (None: the full range N), latency ⌊k (n + 1) / (N + 1)⌋ for the draw k."""
    B = trials.num_trials
    top = cfg.max_latency_steps
    level = top if level is None else level
    if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level <= top:
        raise ValueError(f"latency level must be an integer in [0, {top}], got {level!r}")
    g = torch.Generator().manual_seed(int(seed))
    unc = make_scenario("uncertainty", mode="uniform", uniform_range=cfg.uncertainty_range).sample(
        B, g, device=trials.device, dtype=trials.dtype)
    lat = torch.randint(0, top + 1, (B,), generator=g)
    lat = (lat * (level + 1) // (top + 1) if level < top else lat).to(trials.device)
    base_lat = trials.sample.disturbances(trials.nominal, trials.dt).latency_steps
    ring = top + (0 if base_lat is None else int(base_lat.max()))
    # drawn after the others, so that the uncertainty and latency draws do not depend on rotor_eff_range
    k = (1.0 + cfg.rotor_eff_range * (2 * torch.rand(B, 4, generator=g, dtype=torch.float64) - 1)
         ).to(trials.device, trials.dtype) if cfg.rotor_eff_range > 0 else None
    nominal = None
    if cfg.nominal_share > 0:  # the last envs of the batch keep the experiment's own draw alone
        nominal = torch.arange(B, device=trials.device) >= B - max(1, round(cfg.nominal_share * B))
        lat = torch.where(nominal, torch.zeros_like(lat), lat)
        unc = dataclasses.replace(unc, factors={n: torch.where(nominal.view(-1, *([1] * (f.dim() - 1))),
                                                               torch.ones_like(f), f)
                                                for n, f in unc.factors.items()})
        if k is not None:
            k = torch.where(nominal[:, None], torch.ones_like(k), k)
    sample = RobustSample(trials.sample.name, B, trials.sample.intensity, base=trials.sample, uncertainty=unc,
                          extra_latency=lat, rotor_eff=k, latency_ring=ring, nominal=nominal)
    return dataclasses.replace(trials, sample=sample, true_params=scale_rotors(trials.true_params, k),
                               reference_params=unc.reference_params(trials.reference_params))


class RobustStream(TrialStream):
    """A `TrialStream` whose training and held-out trials carry the perturbations of `robust` (each batch from
    its own stream of the run seed: "robust-train" / index, "robust-heldout")."""

    def __init__(self, *args: Any, robust: RobustConfig, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.robust = robust
        self.latency_level = robust.max_latency_steps
        self._robust_heldout: dict[int, Trials] = {}

    def __call__(self, i: int) -> Trials:
        return perturb(super().__call__(i), self.robust, stream_seed(self.seed, "robust-train", i),
                       self.latency_level)

    def heldout(self) -> Trials:
        """The held-out trials at the current latency level (the same draws at every level)."""
        n = self.latency_level
        if n not in self._robust_heldout:
            self._robust_heldout[n] = perturb(super().heldout(), self.robust,
                                              stream_seed(self.seed, "robust-heldout"), n)
        return self._robust_heldout[n]


class LatencyCurriculum:
    """The latency curriculum of a `RobustStream` and the `Problem` flying it (module docstring): `level`
    (current), `top` (N); `flown(score)`: the share of held-out trials whose largest position error stays
    ≤ `e_th` m reaches `success` (`share(score)`: that share); `set(level)` moves the stream's training and held-out trials (the problem's
    `heldout`) to that level."""

    def __init__(self, stream: RobustStream, problem: Any, e_th: float, success: float = CURRICULUM_SUCCESS
                 ) -> None:
        self.stream, self.problem, self.e_th, self.success = stream, problem, float(e_th), float(success)
        self.top = stream.robust.max_latency_steps

    @property
    def level(self) -> int:
        return self.stream.latency_level

    def share(self, score: Any) -> float:
        """The share of `score`'s held-out trials whose largest position error stays ≤ `e_th`."""
        errs = score.max_err
        return sum(e <= self.e_th for e in errs) / len(errs) if errs else 0.0

    def flown(self, score: Any) -> bool:
        errs = score.max_err
        return bool(errs) and sum(e <= self.e_th for e in errs) >= self.success * len(errs)

    def set(self, level: int) -> None:
        if not 0 <= level <= self.top:
            raise ValueError(f"latency level must be in [0, {self.top}], got {level!r}")
        self.stream.latency_level = level
        self.problem.heldout = self.stream.heldout()




# ---------------------------------------------------------------------- the tuning run's objective
#: the robust knobs of a `TuneOptions` whose None means "the controller's default": a controller class may
#: declare its own in a `robust_defaults` class attribute (knob → value; docs/tuning.md), else these
ROBUST_KNOB_DEFAULTS = {"robust_latency_steps": 5, "robust_nominal_share": 0.0,
                        "heading_weight": ROBUST_HEADING_WEIGHT}


def controller_defaults(controller: str | None) -> dict[str, Any]:
    """The robust knobs controller `controller`'s class declares (`robust_defaults`; {} for none or None)."""
    if controller is None:
        return {}
    from diffquad.control import registry

    table = dict(getattr(registry.info(controller).cls, "robust_defaults", None) or {})
    bad = sorted(set(table) - set(ROBUST_KNOB_DEFAULTS))
    if bad:
        raise ValueError(f"controller {controller!r} declares robust_defaults for {bad}; allowed: "
                         f"{', '.join(ROBUST_KNOB_DEFAULTS)}")
    return table


def knob(opts: Any, name: str) -> Any:
    """Robust knob `name` of a `TuneOptions`: its value, or where None the controller's default
    (`controller_defaults`), or `ROBUST_KNOB_DEFAULTS`."""
    v = getattr(opts, name, None)
    if v is not None:
        return v
    return controller_defaults(getattr(opts, "controller", None)).get(name, ROBUST_KNOB_DEFAULTS[name])


def robust_config(opts: Any) -> RobustConfig | None:
    """The robust perturbations of a `TuneOptions` (None with `robust` off)."""
    if not opts.robust:
        return None
    try:
        return RobustConfig(uncertainty_range=opts.robust_uncertainty,
                            max_latency_steps=knob(opts, "robust_latency_steps"),
                            rotor_eff_range=opts.robust_rotor_eff, latency_curriculum=opts.latency_curriculum,
                            nominal_share=knob(opts, "robust_nominal_share"))
    except ValueError as e:  # name the options' fields (the CLI's flags), not this record's
        msg = str(e).replace("uncertainty_range", "robust_uncertainty").replace(
            "max_latency_steps", "robust_latency_steps").replace("rotor_eff_range", "robust_rotor_eff").replace(
            "latency_curriculum", "latency_curriculum (--latency_curriculum on/off)").replace(
            "nominal_share", "robust_nominal_share")
        raise ValueError(msg) from None


def loss_config(opts: Any) -> LossConfig:
    """The loss weights of a `TuneOptions`: `heading_weight` None means the objective's default
    (with `robust` on the controller's `robust_defaults` value, else `ROBUST_HEADING_WEIGHT`; 0 with it off);
    `ValueError` for bad values."""
    rc = robust_config(opts)
    h = opts.heading_weight
    if h is None:
        h = knob(opts, "heading_weight") if rc is not None else 0.0
    return LossConfig(heading_weight=h, effort_weight=opts.effort_weight)


def make_stream(opts: Any) -> TrialStream:
    """The training / held-out trial stream of a `TuneOptions` (a `RobustStream` with `robust` on): the trials
    of its record `opts.run`, `opts.batch` per iteration of `opts.horizon` s."""
    rc = robust_config(opts)
    args = (opts.run, opts.batch, opts.horizon)
    return TrialStream(*args) if rc is None else RobustStream(*args, robust=rc)


def curriculum(opts: Any, stream: TrialStream, problem: Any) -> LatencyCurriculum | None:
    """The latency curriculum of a tuning run (None: robust off, the curriculum off, or no latency drawn)."""
    rc = robust_config(opts)
    if rc is None or not rc.latency_curriculum or rc.max_latency_steps == 0 or not isinstance(stream, RobustStream):
        return None
    return LatencyCurriculum(stream, problem, opts.run.e_th)


def describe(opts: Any, dt: float) -> dict[str, Any]:
    """The objective of a `TuneOptions`, JSON-able (for `gains.tune.json`)."""
    rc = robust_config(opts)
    lc = loss_config(opts)
    out = {"robust": rc is not None, "heading_weight": lc.heading_weight, "effort_weight": lc.effort_weight,
           "e_max": lc.e_max}
    if rc is not None:
        out.update({k: v for k, v in rc.describe(dt).items() if k != "heading_weight"})
        if rc.latency_curriculum:
            out["curriculum_e_th"] = opts.run.e_th
    return out


__all__ = [
    "CURRICULUM_SUCCESS",
    "ROBUST_HEADING_WEIGHT",
    "ROBUST_KNOB_DEFAULTS",
    "LatencyCurriculum",
    "RobustConfig",
    "RobustSample",
    "RobustStream",
    "controller_defaults",
    "curriculum",
    "describe",
    "knob",
    "loss_config",
    "make_stream",
    "perturb",
    "robust_config",
    "scale_rotors",
]
