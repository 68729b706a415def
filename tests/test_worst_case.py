"""The worst-case disturbance search (`diffquad.optim.adversary`) and what it builds on: knot profiles in the
simulator, per-trial parameters and search in `diffquad.optim`, `eval/run.py --worst_case`."""

from __future__ import annotations

import json
import math

import pytest
import torch
from cli_scripts import exit_code, load_script

from diffquad.core.disturbance import Disturbances, KnotProfile, ProfileWind
from diffquad.core.params import QuadParams
from diffquad.core.sim import QuadSim
from diffquad.optim.methods import SearchConfig, search
from diffquad.optim.params import Ball, Param, ParamSpace
from diffquad.optim.problem import GradResult


# ---------------------------------------------------------------------- profiles in the simulator
def test_knot_profile_interpolates_and_holds():
    knots = torch.tensor([[[0.0, 0.0, 0.0], [1.0, -2.0, 0.5], [3.0, 0.0, 0.0]]], dtype=torch.float64)
    p = KnotProfile(knots, 0.5)
    at = lambda t: p(torch.tensor([t], dtype=torch.float64))[0].tolist()
    assert at(0.0) == [0.0, 0.0, 0.0]
    assert at(0.25) == pytest.approx([0.5, -1.0, 0.25])
    assert at(0.75) == pytest.approx([2.0, -1.0, 0.25])
    assert at(1.0) == pytest.approx([3.0, 0.0, 0.0]) and at(7.0) == pytest.approx([3.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="knots"):
        KnotProfile(torch.zeros(2, 3), 0.5)
    with pytest.raises(ValueError, match="knot_dt"):
        KnotProfile(knots, 0.0)


def _fly_open_loop(d: Disturbances, steps: int = 20) -> torch.Tensor:
    p = QuadParams.preset("large_quad", 2)
    sim = QuadSim(p, 0.01, disturbances=d)
    cmd = p.hover_rotor_speeds()
    for _ in range(steps):
        sim.step(cmd)
    return sim.state.flat()


def test_constant_profiles_match_the_constant_inputs_bit_for_bit():
    f = torch.tensor([[0.3, -0.2, 0.1], [0.0, 0.5, -0.4]])
    tq = torch.tensor([[0.01, 0.0, -0.02], [0.0, 0.03, 0.0]])
    const = _fly_open_loop(Disturbances(force=f, torque=tq))
    prof = _fly_open_loop(Disturbances(force_profile=KnotProfile(f[:, None].expand(2, 4, 3), 0.5),
                                       torque_profile=KnotProfile(tq[:, None].expand(2, 4, 3), 0.5)))
    assert torch.equal(const, prof)
    # a profile does change the flight, and a wind profile moves the vehicle downwind
    assert not torch.equal(const, _fly_open_loop(Disturbances()))
    w = torch.tensor([[3.0, 0.0, 0.0], [0.0, -3.0, 0.0]])[:, None].expand(2, 3, 3)
    windy = _fly_open_loop(Disturbances(wind=ProfileWind(KnotProfile(w, 0.5))), steps=50)
    calm = _fly_open_loop(Disturbances(), steps=50)
    assert windy[0, 0] > calm[0, 0] and windy[1, 1] < calm[1, 1]


def test_reset_keeps_the_installed_profile_and_rejects_a_new_one():
    p = QuadParams.preset("large_quad", 2)
    prof = KnotProfile(torch.ones(2, 2, 3), 0.5)
    sim = QuadSim(p, 0.01, disturbances=Disturbances(force_profile=prof))
    sim.reset(torch.tensor([0]), disturbances=Disturbances(force=torch.zeros(2, 3)))
    assert sim.disturbances.force_profile is prof
    with pytest.raises(ValueError, match="force_profile"):
        sim.reset(torch.tensor([0]), disturbances=Disturbances(force_profile=KnotProfile(torch.ones(2, 2, 3), 0.5)))


# ---------------------------------------------------------------------- the per-trial search on a toy system
class ToyProblem:
    """x_{k+1} = a_b x_k + u_b(t_k) for B trials (x ∈ R³, x_0 = 0, T steps of 0.1 s), u a knot profile
    within ‖u‖ ≤ I; loss = −‖x_T‖. The worst case is u ≡ I·d for any unit d: ‖x_T‖ = I Σ_k a^k."""

    def __init__(self, a: torch.Tensor, radius: float, G: int = 5, T: int = 20, dt: float = 0.1) -> None:
        self.a, self.T, self.dt, self.G = a, T, dt, G
        self.knot_dt = (T - 1) * dt / (G - 1)
        B = a.numel()
        self.space = ParamSpace([Param("u", (B, G, 3), Ball(radius), per_trial=True)])
        self.heldout = None

    def _losses(self, z):
        u = KnotProfile(self.space.decode(z)["u"], self.knot_dt)
        x = torch.zeros(self.a.numel(), 3, dtype=z.dtype)
        for k in range(self.T):
            x = self.a[:, None] * x + u(torch.full_like(self.a, k * self.dt))
        return -x.norm(dim=-1)

    def loss_grad(self, z, trials) -> GradResult:
        zl = z.detach().clone().requires_grad_(True)
        per = self._losses(zl)
        (g,) = torch.autograd.grad(per.sum(), zl)
        return GradResult(float(per.detach().mean()), g.detach(), 1.0, 1.0, float(per.numel() * self.T * self.dt),
                          per.detach())

    def env_losses(self, z, trials):
        with torch.no_grad():
            return self._losses(z.double()), float(self.a.numel() * self.T * self.dt)


def test_toy_linear_system_reaches_the_known_worst_case():
    a = torch.tensor([0.5, 0.9, 1.0], dtype=torch.float64)
    radius = 2.0
    prob = ToyProblem(a, radius)
    optimum = radius * torch.stack([(ai ** torch.arange(prob.T, dtype=torch.float64)).sum() for ai in a])
    z0 = 0.3 * torch.randn(prob.space.dim, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    res = search(prob, z0, SearchConfig(method="adam", iterations=60, lr=0.2, clip=None, per_trial=True))
    found = -torch.tensor(res.best.per_env, dtype=torch.float64)
    assert torch.allclose(found, optimum, rtol=0.01), (found, optimum)
    u = prob.space.decode(res.best_z)["u"]
    assert float(u.norm(dim=-1).max()) <= radius * (1 + 1e-12)  # the projection keeps every knot in the ball
    # random search with the same budget is worse on this problem, and per trial never better than the start
    rnd = search(prob, z0, SearchConfig(method="random", iterations=60, popsize=2, spread=1.0, per_trial=True))
    assert (-torch.tensor(rnd.best.per_env, dtype=torch.float64) <= found + 1e-9).all()
    assert (torch.tensor(rnd.best.per_env) <= torch.tensor(rnd.start.per_env)).all()


def test_per_trial_space_select_and_ball_projection():
    space = ParamSpace([Param("k", (2, 2, 3), Ball(1.0), per_trial=True)])
    assert space.trial_of().tolist() == [0] * 6 + [1] * 6
    a, b = torch.zeros(12), torch.ones(12)
    assert space.select(a, b, torch.tensor([False, True])).tolist() == [0.0] * 6 + [1.0] * 6
    z = space.project(torch.full((12,), 3.0))
    assert torch.allclose(z.reshape(4, 3).norm(dim=-1), torch.ones(4, dtype=z.dtype))
    with pytest.raises(ValueError, match="3-vectors"):
        Param("bad", (2, 2), Ball(1.0), per_trial=True)


# ---------------------------------------------------------------------- the closed-loop search
def _tiny(experiment: str, intensity: float, seed: int = 0):
    from diffquad.control.registry import make_controller
    from diffquad.optim.adversary import WorstCaseConfig, worst_case

    ctrls = {"geo": lambda: make_controller("geo")}
    return worst_case(ctrls, setting="clean", experiment=experiment, num_trials=2, duration=0.6, seed=seed,
                      worst=WorstCaseConfig(intensity=intensity, iterations=2, restarts=2, draws=2, knot_dt=0.25))


@pytest.mark.parametrize("experiment, intensity", [("force", 0.8), ("wind", 2.0)])
def test_found_disturbance_respects_its_bound_and_is_deterministic(experiment, intensity):
    pytest.importorskip("classical")
    r1 = _tiny(experiment, intensity)
    c = r1.controllers["geo"]
    assert c.method == "adam" and c.iterations == 2
    knots = c.found.values["knots"]
    assert knots.shape == (2, 3, 3)  # 0.6 s at 0.25 s: knots at 0, 0.25, 0.5
    reach = r1.config.reach  # the knots' ball (wind: 2 I, so a draw on the bound can be turned around)
    assert reach == (2.0 if experiment == "wind" else 1.0)
    assert float(knots.norm(dim=-1).max()) <= reach * intensity * (1 + 1e-6)
    assert 0 < c.max_norm <= intensity * (1 + 1e-5)  # the applied profile, checked on the re-simulation
    assert c.draws["pos_rmse"].shape == (2, 2) and c.worst["pos_rmse"].shape == (2,)
    r2 = _tiny(experiment, intensity)
    assert torch.equal(knots, r2.controllers["geo"].found.values["knots"])
    assert torch.equal(c.worst["pos_rmse"], r2.controllers["geo"].worst["pos_rmse"])


# ---------------------------------------------------------------------- eval/run.py --worst_case
@pytest.fixture(scope="module")
def cli():
    return load_script("eval_run_worst_case", "eval/run.py")


BAD = [
    (["--experiment", "no", "--worst_case"], "has no disturbance to search"),
    (["--experiment", "latency", "--worst_case"], "no searchable disturbance"),
    (["--experiment", "uncertainty", "--worst_case", "--intensity", "1"], "must be < 1"),
    (["--experiment", "rotoreff", "--worst_case", "--intensity", "1.5"], "must be ≤ 0.99"),
    (["--experiment", "uncertainty", "--uncertainty", "scaled", "--worst_case"], "uniform mode's box"),
    (["--experiment", "force", "--worst_case", "--when2fail"], "choose one"),
    (["--worst_case", "--delay_margin"], "choose one"),
    (["--experiment", "force", "--worst_case", "--intensity", "-1"], "must be a finite number > 0"),
    (["--experiment", "wind", "--worst_case", "--intensity", "0"], "must be a finite number > 0"),
    (["--experiment", "force", "--worst_case", "--intensity", "lots"], "invalid float value"),
    (["--experiment", "force", "--worst_case", "--worst_case_iterations", "0"], "--worst_case_iterations"),
    (["--experiment", "force", "--worst_case", "--worst_case_objective", "mean"], "invalid choice"),
]


@pytest.mark.parametrize("argv, msg", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_cli_errors_exit_2(cli, capsys, argv, msg):
    code, err = exit_code(cli, ["--controller", "geo", *argv, "--no_progress"], capsys)
    assert code == 2
    assert msg in err


def test_cli_writes_worst_case_json_and_figure(cli, tmp_path):
    pytest.importorskip("classical")
    out = tmp_path / "wc"
    assert cli.main(["--controller", "geo", "--setting", "clean", "--experiment", "torque", "--worst_case",
                     "--intensity", "0.05", "--num_trials", "2", "--duration", "0.5", "--worst_case_iterations",
                     "1", "--worst_case_objective", "max", "--out", str(out), "--no_progress"]) == 0
    d = json.loads((out / "worst_case.json").read_text())
    assert d["experiment"] == "torque" and d["intensity"] == 0.05 and d["objective"] == "max"
    c = d["controllers"]["geo"]
    assert c["method"] == "adam" and c["iterations"] == 1
    assert c["max_norm"] <= 0.05 * (1 + 1e-5)
    assert len(c["worst_disturbance"]["knots"]) == d["num_knots"] == 2
    assert all(math.isfinite(c[k]["pos_rmse"]["mean"]) for k in ("random", "worst_case"))
    assert d["setting"] == "clean"
    assert (out / "worst_case_torque.png").stat().st_size > 0


def test_random_search_path_spends_its_budget_within_the_bounds():
    pytest.importorskip("classical")
    from diffquad.control.registry import make_controller
    from diffquad.optim.adversary import WorstCaseConfig, worst_case

    budget = 2 * 2 * 2 * 0.6  # two flights of 2 trials × 2 starts × 0.6 s
    res = worst_case({"geo": lambda: make_controller("geo")}, setting="clean", experiment="torque", num_trials=2, duration=0.6,
                     worst=WorstCaseConfig(intensity=0.05, draws=2, knot_dt=0.25, method="random",
                                           random_budget=budget, popsize=2))
    c = res.controllers["geo"]
    assert c.method == "random"
    assert budget <= c.env_seconds <= budget + 2 * 2 * 0.6 + 1e-9  # stops at the flight that reaches it
    assert c.max_norm <= 0.05 * (1 + 1e-5)


def test_default_iterations_are_the_experiments_and_an_explicit_count_is_kept():
    from diffquad.optim.adversary import DEFAULT_ITERATIONS, ITERATIONS, WorstCaseConfig

    assert WorstCaseConfig().for_experiment("force").iterations == ITERATIONS["force"] == 3
    assert WorstCaseConfig().for_experiment("wind").iterations == DEFAULT_ITERATIONS == 5
    assert WorstCaseConfig(iterations=7).for_experiment("force").iterations == 7
    with pytest.raises(ValueError, match="iterations"):
        WorstCaseConfig(iterations=0)
