"""What the worst-case search (`diffquad.optim.adversary`) moves: one bounded parametrisation per experiment.

A batch of N disturbances is a `Points`: `values`, the searched variables (name → [N, …], physical units,
differentiable), and `fixed`, a part taken from the start a search began at and never moved (name → [N, …]).
`Adversary.flight_parts(points, trials)` turns them into the trials' true / reference vehicles and the
`Disturbances` the simulator applies, so a random draw, a search iterate and the re-simulation of the found
disturbance all fly through the same code (the same numbers for the same point).

| experiment | searched variables | bound (budget I) | map (z: what Adam moves) | fixed part | enters as |
|---|---|---|---|---|---|
| `force` | knots [G,3] N (world) | ‖v(t)‖ ≤ I N | knot = I·z, z projected onto the unit ball | base b [T,3] | `force_profile` |
| `torque` | knots [G,3] N m (body) | ‖v(t)‖ ≤ I N m | as force | base b [T,3] | `torque_profile` |
| `wind` | knots [G,3] m/s (world) | ‖w(t)‖ ≤ I m/s | knot = reach·I·z (reach 2), as force | base b [T,3] | `ProfileWind` |
| `payload` | mass ratio ρ, attach point r [3] (arm lengths, body) | 0 ≤ ρ ≤ I; ‖r‖∞ ≤ offset | ρ = I·z, r = offset·z, clamped | on/off schedule | `payload_mass` = ρ m, `payload_offset` = r · arm |
| `rotoreff` | loss δ_i of rotors 1–4 | 0 ≤ δ_i ≤ I (I < 1) | δ = I·z, clamped | — | true `motor_eff` × (1 − δ_i) |
| `uncertainty` | δ_j of the 15 reference-model factors | −I ≤ δ_j ≤ I (I < 1) | δ = I·z, clamped | — | reference × (1 + δ_j) |

Profiles (force, torque, wind): v(t_k) = P_I(b_k + u(t_k)) at the start t_k = k·dt of every control period,
u linear between G knots spaced `knot_dt` s apart (`KnotProfile`) and P_I the radial projection onto the
ball ‖v‖ ≤ I (identity inside it; continuous, differentiable almost everywhere). b is zero for a search
started from knots; a search started from a draw of the experiment's own sampler keeps that draw's
per-period values as b and starts at u = 0, so its first iterate is exactly that draw (gusts between the
knots included). Every applied value is within the ball, whatever b and u are.

Payload: the schedule (attached from t = 0, or a sampler draw's attach/detach times, start off) is not
searched (a switch time has no useful gradient); ρ and r are. Offset range: the payload experiment's,
each body-axis component within ± `PayloadConfig.offset` (0.2) arm lengths.

Rotor effectiveness k_i = 1 − δ_i ∈ [1 − I, 1]: the `rotoreff` experiment draws 1 + U(−I, I) (the issue's
1 ± I), but a factor above 1, a rotor stronger than its model, is not a fault a vehicle suffers; the search
keeps to losses. The sampler's draws are projected into the set (factors above 1 set to 1).
I ≤ `RotorEffConfig.max_delta` (0.99): every rotor keeps some thrust.

Model uncertainty: the box of the experiment's `uniform` mode, every perturbed reference parameter (mass,
inertia diagonal ×3, arm length, k_thrust, k_torque, tau_motor, omega_max, drag ×3, rotor_drag ×3; the
order of `diffquad.scenarios.uncertainty.PERTURBED`) × (1 + δ_j), −I ≤ δ_j ≤ I, I < 1; the `scaled` mode
is refused. The box maps are projections (clamps) rather than a sigmoid so that the box's faces, where the
worst case often lies and the sampler's draws sit (payload ratio exactly I), are reachable.

Reach: the knots lie in the ball ‖u‖ ≤ reach · I (`ProfileAdversary(reach=…)`; `uniform` draws stay in
‖u‖ ≤ I), so a search started on a base at the bound can reverse it, not only cancel it; every applied value
is still projected into ‖v‖ ≤ I. One-sided gradient (`one_sided`): `BaseKnotProfile` passes, beside P's own
derivative, the radial part of the gradient at the bound where a descent step points into the ball.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from diffquad.core.disturbance import Disturbances, KnotProfile, ProfileWind, schedule_active
from diffquad.evaluation.config import InputError
from diffquad.evaluation.trials import Trials
from diffquad.optim.params import Affine, Ball, Param, ParamSpace
from diffquad.scenarios import make_scenario
from diffquad.scenarios.payload import PayloadSample
from diffquad.scenarios.rotor_eff import RotorEffSample
from diffquad.scenarios.uncertainty import PERTURBED, UncertaintySample

#: experiment → (unit, frame, what is bounded)
SEARCHABLE = {"force": ("N", "world", "external force"), "torque": ("N m", "body", "external torque"),
              "wind": ("m/s", "world", "wind velocity (mean and gusts)"),
              "payload": ("kg/kg", "body", "payload mass ratio"),
              "rotoreff": ("1", "rotors", "rotor effectiveness loss"),
              "uncertainty": ("1", "reference model", "reference-model factor deviation")}
PROFILE_EXPERIMENTS = ("force", "torque", "wind")


@dataclass(eq=False)
class Points:
    """N disturbances: searched `values` and `fixed` parts, each name → [N, …]; `z`: the values' search
    coordinates (name → [N, …], float64 CPU) where known (`Adversary.canonical`)."""

    values: dict[str, Tensor]
    fixed: dict[str, Tensor] = dataclasses.field(default_factory=dict)
    z: dict[str, Tensor] = dataclasses.field(default_factory=dict)

    @property
    def size(self) -> int:
        return next(iter(self.values.values())).shape[0]

    def index(self, idx: Tensor) -> Points:
        """The points idx [M] (long)."""
        pick = lambda d: {k: v[idx.to(v.device)] for k, v in d.items()}
        return Points(pick(self.values), pick(self.fixed), pick(self.z))

    def repeat(self, copies: int) -> Points:
        """`copies` tiled copies (point j·N + i is point i)."""
        return self.index(torch.arange(self.size).repeat(copies))

    def to(self, device, dtype) -> Points:
        """values and fixed parts on `device`, floating ones as `dtype` (z unchanged)."""
        cast = lambda d: {k: (v.to(device, dtype) if v.is_floating_point() else v.to(device)) for k, v in d.items()}
        return Points(cast(self.values), cast(self.fixed), self.z)

    def detach(self) -> Points:
        det = lambda d: {k: v.detach() for k, v in d.items()}
        return Points(det(self.values), det(self.fixed), det(self.z))

    @staticmethod
    def cat(parts: list[Points]) -> Points:
        join = lambda name: {k: torch.cat([getattr(p, name)[k] for p in parts]) for k in getattr(parts[0], name)}
        return Points(join("values"), join("fixed"), join("z"))


def random_ball(n: int, g: torch.Generator, radius: float, dim: int = 3) -> Tensor:
    """[n, dim] points uniform in the ball of `radius` (float64)."""
    v = torch.randn((n, dim), generator=g, dtype=torch.float64)
    v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    r = torch.rand((n, 1), generator=g, dtype=torch.float64) ** (1.0 / dim)
    return radius * r * v


class ClippedWind:
    """A `WindModel` whose velocity is `inner`'s projected into the ball ‖w‖ ≤ radius (m/s) every period."""

    def __init__(self, inner, radius: float) -> None:
        self.inner, self.radius = inner, float(radius)
        self.batch_size = inner.batch_size

    def reset(self, env_ids: Tensor | None = None) -> None:
        self.inner.reset(env_ids)

    def step(self, dt: float) -> Tensor:
        return project_ball(self.inner.step(dt), self.radius)


def project_ball(v: Tensor, radius: float) -> Tensor:
    """v [..., 3] radially projected onto ‖v‖ ≤ radius (identity inside)."""
    return v / (v.norm(dim=-1, keepdim=True) / radius).clamp_min(1.0)


class _OneSidedProjection(torch.autograd.Function):
    """Forward: `project_ball(v, radius)` exactly. Backward: P's own derivative, plus, where v is at or beyond
    the bound, the radial part of the incoming gradient g when a descent step (−g) points inward, i.e. into
    the set: the step projected gradient descent on the applied value takes there (an outward step is cut
    by the bound, an inward one is not). P's own derivative has no radial part at the bound, so without this
    a search whose start lies on the bound (a sampler draw at full strength) never learns that a weaker
    value there would hurt the controller more."""

    @staticmethod
    def forward(ctx, v: Tensor, radius: float) -> Tensor:
        n = v.norm(dim=-1, keepdim=True)
        ctx.save_for_backward(v, n)
        ctx.radius = radius
        return v / (n / radius).clamp_min(1.0)

    @staticmethod
    def backward(ctx, g: Tensor):
        v, n = ctx.saved_tensors
        r = v / n.clamp_min(1e-30)
        gr = (g * r).sum(-1, keepdim=True)
        out = ctx.radius / n.clamp_min(1e-30) * (g - gr * r)  # beyond the bound: tangential, scaled
        at = n >= ctx.radius * (1 - 1e-6)
        out = out + r * gr.clamp_min(0.0)
        return torch.where(at, out, g), None


class BaseKnotProfile:
    """v(t) = P_radius(base[k] + u(t)) with k = round(t / dt) (clamped to the T periods of `base` [N,T,3]) and
    u the `KnotProfile` of `knots` [N,G,3]; a profile for `Disturbances` / `ProfileWind` (differentiable)."""

    def __init__(self, base: Tensor, knots: Tensor, knot_dt: float, dt: float, radius: float,
                 one_sided: bool = False) -> None:
        self.base, self.knots, self.dt, self.radius = base, knots, float(dt), float(radius)
        self.one_sided = bool(one_sided)
        self.inner = KnotProfile(knots, knot_dt)
        self.batch_size = knots.shape[0]
        self._rows = torch.arange(self.batch_size, device=knots.device)

    def __call__(self, t: Tensor) -> Tensor:
        k = (t.to(torch.float64) / self.dt).round().long().clamp(0, self.base.shape[1] - 1).to(self.base.device)
        v = self.base[self._rows, k].to(self.knots.dtype) + self.inner(t)
        if self.one_sided and v.requires_grad:
            return _OneSidedProjection.apply(v, self.radius)
        return project_ball(v, self.radius)

    def repeat(self, copies: int) -> BaseKnotProfile:
        return BaseKnotProfile(self.base.repeat(copies, 1, 1), self.knots.repeat(copies, 1, 1), self.inner.knot_dt,
                               self.dt, self.radius, self.one_sided)


def _noise(trials: Trials) -> dict:
    cfg = trials.config
    return {"motor_noise_std": cfg.motor_noise, "motor_noise_clip": cfg.motor_noise_clip}


class Adversary:
    """One experiment's parametrisation (module docstring): `params(n)`, `uniform` and `sampler` draws,
    `flight_parts`, `extent` (the bounded magnitude a re-simulation applied, per env)."""

    experiment: str

    def __init__(self, experiment: str, intensity: float, trials: Trials, knot_dt: float) -> None:
        self.experiment, self.intensity, self.knot_dt = experiment, float(intensity), float(knot_dt)
        self.dt, self.steps = trials.dt, round(trials.duration / trials.dt)
        self.options = dict(trials.config.scenario_options)
        self.trials_per_copy = trials.num_trials

    def canonical(self, p: Points) -> Points:
        """`p` with its search coordinates z (z = project(inverse(x)) per parameter) and its values recomputed
        from them as the search decodes them (x = forward(z)), so a draw and a search started at it fly
        the same numbers."""
        z, x = {}, {}
        for par in self.params(p.size):
            t = par.transform
            z[par.name] = t.project(t.inverse(p.values[par.name].detach().double().cpu()))
            x[par.name] = t.forward(z[par.name])
        return Points(x, p.fixed, z)

    def flat_z(self, p: Points) -> Tensor:
        """The search vector z [D] of `p` (its parameters in order; `p` canonical)."""
        return torch.cat([p.z[par.name].reshape(-1) for par in self.params(p.size)])

    def scenario(self, **extra):
        return make_scenario(self.experiment, **{**self.options, **extra})

    def params(self, n: int) -> list[Param]:
        raise NotImplementedError

    def describe_space(self) -> list[dict]:
        """Per searched parameter of one trial: name, shape, map and bounds (JSON)."""
        rows = ParamSpace(self.params(1)).describe()
        return [{**r, "shape": r["shape"][1:]} for r in rows]

    def uniform(self, n: int, g: torch.Generator) -> Points:
        raise NotImplementedError

    def sampler(self, n: int, g: torch.Generator, trials: Trials) -> Points:
        raise NotImplementedError

    def flight_parts(self, p: Points, trials: Trials) -> tuple[Trials, Disturbances]:
        raise NotImplementedError

    def extent(self, p: Points, rec) -> Tensor:
        """The largest bounded magnitude per env (values only; profiles override with the flown ones)."""
        v = next(iter(p.values.values())).detach()
        return v.abs().reshape(v.shape[0], -1).amax(-1).double().cpu()

    def describe(self, p: Points, b: int) -> dict:
        """Point b as plain Python (JSON)."""
        out = {k: v[b].detach().double().cpu().tolist() for k, v in p.values.items()}
        out.update({k: v[b].detach().double().cpu().tolist() for k, v in p.fixed.items() if k != "base"})
        return out


class ProfileAdversary(Adversary):
    """force / torque / wind: knot profiles over a per-period base (module docstring)."""

    def __init__(self, experiment, intensity, trials, knot_dt, reach: float = 1.0,
                 one_sided: bool = False) -> None:
        super().__init__(experiment, intensity, trials, knot_dt)
        self.G = math.floor(trials.duration / knot_dt + 1e-9) + 1
        self.reach, self.one_sided = float(reach), bool(one_sided)

    def params(self, n: int) -> list[Param]:
        return [Param("knots", (n, self.G, 3), Ball(self.reach * self.intensity), per_trial=True)]

    def uniform(self, n: int, g: torch.Generator) -> Points:
        knots = random_ball(n * self.G, g, self.intensity).reshape(n, self.G, 3)
        return Points({"knots": knots}, {"base": torch.zeros(n, self.steps, 3, dtype=torch.float64)})

    def sampler(self, n: int, g: torch.Generator, trials: Trials) -> Points:
        """The experiment's sampler at I as bases (force / torque: variant "direction", magnitude exactly I,
        the normal-mode on/off schedule; wind: the setting's wind at mean speed I, projected into the ball)."""
        opts = {"variant": "direction"} if self.experiment != "wind" else {}
        sample = self.scenario(**opts).sample(n, g, self.intensity, device=trials.device, dtype=trials.dtype)
        ts = torch.arange(self.steps, dtype=torch.float64) * self.dt
        if self.experiment == "wind":
            wind = ClippedWind(sample.disturbances(trials.nominal, self.dt).wind, self.intensity)
            base = torch.stack([wind.step(self.dt).detach().double().cpu() for _ in ts], 1)
        else:
            vec, sw = sample.vector.detach().double().cpu(), sample.switch.detach().double().cpu()
            on = torch.stack([schedule_active(sw, t.expand(n)) for t in ts], 1)  # [n, T]
            base = project_ball(vec[:, None, :] * on[..., None].double(), self.intensity)
        return Points({"knots": torch.zeros(n, self.G, 3, dtype=torch.float64)}, {"base": base})

    def profile(self, p: Points) -> BaseKnotProfile:
        return BaseKnotProfile(p.fixed["base"], p.values["knots"], self.knot_dt, self.dt, self.intensity,
                               self.one_sided)

    def flight_parts(self, p: Points, trials: Trials) -> tuple[Trials, Disturbances]:
        prof = self.profile(p)
        key = {"force": "force_profile", "torque": "torque_profile"}.get(self.experiment)
        d = Disturbances(**{key: prof}, **_noise(trials)) if key else \
            Disturbances(wind=ProfileWind(prof), **_noise(trials))
        return trials, d

    def applied(self, p: Points) -> Tensor:
        """v(t_k) at every control period [N, T, 3] (CPU float64)."""
        prof = self.profile(p.detach())
        n = p.size
        ts = torch.arange(self.steps, dtype=torch.float64) * self.dt
        with torch.no_grad():
            return torch.stack([prof(t.expand(n)) for t in ts], 1).double().cpu()

    def extent(self, p: Points, rec) -> Tensor:
        if self.experiment == "wind":
            return rec.wind.detach().norm(dim=-1).amax(0).double().cpu()
        return self.applied(p).norm(dim=-1).amax(1)

    def describe(self, p: Points, b: int) -> dict:
        return {"knots": p.values["knots"][b].detach().double().cpu().tolist(),
                "from_sampler_draw": bool(p.fixed["base"][b].abs().max() > 0),
                "applied": self.applied(p.index(torch.tensor([b])))[0].tolist()}


class PayloadAdversary(Adversary):
    """payload: mass ratio ρ ∈ [0, I] and attach point within the offset range, schedule fixed."""

    def __init__(self, experiment, intensity, trials, knot_dt) -> None:
        super().__init__(experiment, intensity, trials, knot_dt)
        self.offset = self.scenario().config.offset

    def params(self, n: int) -> list[Param]:
        o = max(self.offset, 1e-12)
        return [Param("mass_ratio", (n,), Affine(0.0, self.intensity, self.intensity), per_trial=True),
                Param("offset_rel", (n, 3), Affine(-self.offset, self.offset, o), per_trial=True)]

    def uniform(self, n: int, g: torch.Generator) -> Points:
        ratio = self.intensity * torch.rand(n, generator=g, dtype=torch.float64)
        off = self.offset * (2 * torch.rand(n, 3, generator=g, dtype=torch.float64) - 1)
        width = self.scenario().config.switch.count[1]
        switch = torch.full((n, width), math.inf, dtype=torch.float64)
        switch[:, 0] = 0.0  # attached from t = 0
        return Points({"mass_ratio": ratio, "offset_rel": off}, {"switch": switch})

    def sampler(self, n: int, g: torch.Generator, trials: Trials) -> Points:
        s = self.scenario().sample(n, g, self.intensity, device="cpu", dtype=torch.float64)
        return Points({"mass_ratio": s.mass_ratio, "offset_rel": s.offset_rel}, {"switch": s.switch})

    def flight_parts(self, p: Points, trials: Trials) -> tuple[Trials, Disturbances]:
        n = p.size
        s = PayloadSample("payload", n, self.intensity, p.values["mass_ratio"], p.values["offset_rel"],
                          p.fixed["switch"], torch.zeros(n, dtype=torch.long))
        d = s.disturbances(trials.nominal, self.dt)
        return trials, dataclasses.replace(d, **_noise(trials))


class RotorEffAdversary(Adversary):
    """rotoreff: per-rotor loss δ_i ∈ [0, I], k_i = 1 − δ_i on the true vehicle."""

    def params(self, n: int) -> list[Param]:
        return [Param("loss", (n, 4), Affine(0.0, self.intensity, self.intensity), per_trial=True)]

    def uniform(self, n: int, g: torch.Generator) -> Points:
        return Points({"loss": self.intensity * torch.rand(n, 4, generator=g, dtype=torch.float64)})

    def sampler(self, n: int, g: torch.Generator, trials: Trials) -> Points:
        s = self.scenario().sample(n, g, self.intensity, device="cpu", dtype=torch.float64)
        return Points({"loss": (1.0 - s.k_eff).clamp_min(0.0)})

    def flight_parts(self, p: Points, trials: Trials) -> tuple[Trials, Disturbances]:
        s = RotorEffSample("rotoreff", p.size, self.intensity, 1.0 - p.values["loss"], self.intensity)
        return dataclasses.replace(trials, true_params=s.true_params(trials.true_params)), \
            Disturbances(**_noise(trials))


class UncertaintyAdversary(Adversary):
    """uncertainty: reference-model factors 1 + δ_j, δ_j ∈ [−I, I] (the uniform mode's box)."""

    width = sum(PERTURBED.values())

    def params(self, n: int) -> list[Param]:
        return [Param("delta", (n, self.width), Affine(-self.intensity, self.intensity, self.intensity),
                      per_trial=True)]

    def uniform(self, n: int, g: torch.Generator) -> Points:
        return Points({"delta": self.intensity * (2 * torch.rand(n, self.width, generator=g, dtype=torch.float64) - 1)})

    def sampler(self, n: int, g: torch.Generator, trials: Trials) -> Points:
        s = self.scenario().sample(n, g, self.intensity, device="cpu", dtype=torch.float64)
        return Points({"delta": torch.cat([s.factors[k].reshape(n, -1) for k in PERTURBED], 1) - 1.0})

    def factors(self, delta: Tensor) -> dict[str, Tensor]:
        out, j = {}, 0
        for k, w in PERTURBED.items():
            f = 1.0 + delta[:, j:j + w]
            out[k] = f[:, 0] if w == 1 else f
            j += w
        return out

    def flight_parts(self, p: Points, trials: Trials) -> tuple[Trials, Disturbances]:
        n = p.size
        s = UncertaintySample("uncertainty", n, self.intensity, self.factors(p.values["delta"]),
                              torch.zeros(n, dtype=p.values["delta"].dtype), "uniform")
        return dataclasses.replace(trials, reference_params=s.reference_params(trials.reference_params)), \
            Disturbances(**_noise(trials))

    def describe(self, p: Points, b: int) -> dict:
        return {k: v[b].detach().double().cpu().tolist() for k, v in self.factors(p.values["delta"]).items()}


def check_limit(experiment: str, intensity: float, options: dict | None = None) -> None:
    """`InputError` where the budget I is beyond what `experiment`'s parametrisation allows (rotoreff:
    I ≤ max_delta; uncertainty: I < 1 and the uniform mode)."""
    options = dict(options or {})
    if experiment == "rotoreff":
        cap = make_scenario("rotoreff", **options).config.max_delta
        if intensity > cap:
            raise InputError(f"worst-case rotoreff: the budget I (largest per-rotor loss) must be ≤ {cap:g} "
                             f"(RotorEffConfig.max_delta), got {intensity!r}")
    if experiment == "uncertainty":
        mode = options.get("mode", "uniform")
        if mode != "uniform":
            raise InputError(f"worst-case uncertainty searches the uniform mode's box; --uncertainty {mode!r} "
                             "is not searchable (use uniform)")
        if not intensity < 1:
            raise InputError(f"worst-case uncertainty: the budget I (largest factor deviation) must be < 1, "
                             f"got {intensity!r}")


ADVERSARIES = {"force": ProfileAdversary, "torque": ProfileAdversary, "wind": ProfileAdversary,
               "payload": PayloadAdversary, "rotoreff": RotorEffAdversary, "uncertainty": UncertaintyAdversary}


def make_adversary(experiment: str, intensity: float, trials: Trials, knot_dt: float,
                   reach: float = 1.0, one_sided: bool = False) -> Adversary:
    """The parametrisation of `experiment` at budget I (profiles: knots within ‖u‖ ≤ reach · I); `InputError`
    where I is outside what it allows."""
    if experiment not in ADVERSARIES:
        raise InputError(f"worst-case search: experiment {experiment!r} has no parametrisation")
    check_limit(experiment, intensity, trials.config.scenario_options)
    if experiment in PROFILE_EXPERIMENTS:
        return ProfileAdversary(experiment, intensity, trials, knot_dt, reach, one_sided)
    return ADVERSARIES[experiment](experiment, intensity, trials, knot_dt)


__all__ = ["ADVERSARIES", "PROFILE_EXPERIMENTS", "SEARCHABLE", "Adversary", "BaseKnotProfile", "ClippedWind",
           "Points", "check_limit", "make_adversary", "project_ball", "random_ball"]
