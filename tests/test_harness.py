"""Evaluation harness: every experiment end to end, schema, determinism, paired trials, failures, when2fail and
delay margin. Short trials (≤ 1 s) keep the file fast on a 2-core CI machine."""

from __future__ import annotations

import json
import math
import re

import pytest
import torch

from diffquad.evaluation import harness, metrics, results
from diffquad.control.controller import THRUST_MOMENTS, Command
from diffquad.core.constants import GRAVITY
from diffquad.core.disturbance import Disturbances
from diffquad.core.params import QuadParams
from diffquad.core.rotation import quat_to_rotmat, wrap_angle, yaw_from_quat
from diffquad.core.sim import QuadSim
from diffquad.core.state import QuadState
from diffquad.evaluation.closed_loop import fly
from diffquad.scenarios import SCENARIOS

SUMMARY_TOP = {"experiment", "trajectory", "intensity", "num_trials", "seed", "controllers"}
SUMMARY_CTRL = {"pos_rmse_mean", "pos_rmse_std", "heading_err_mean_deg", "heading_err_std_deg", "success_rate",
                "n_trials"}


class PD:
    """A tiny cascaded PD controller (thrust + moments) for harness tests; `nan_env` outputs NaN there."""

    name = "pd"
    output_level = THRUST_MOMENTS

    def __init__(self, kp=6.0, kd=4.0, katt=150.0, krate=25.0, dt=0.01, nan_env=None):
        self.kp, self.kd, self.katt, self.krate, self.dt, self.nan_env = kp, kd, katt, krate, dt, nan_env
        self.calls = 0

    def reset(self, reference_params, env_ids=None):
        self.m = reference_params.mass
        self.J = torch.diagonal(reference_params.inertia, dim1=-2, dim2=-1)

    def __call__(self, obs, ref):
        self.calls += 1
        s = obs.state
        e3 = torch.tensor((0.0, 0.0, GRAVITY), dtype=s.pos.dtype)
        a = ref.acc + self.kp * (ref.pos - s.pos) + self.kd * (ref.vel - s.vel) + e3
        R = quat_to_rotmat(s.quat)
        b3 = R[..., :, 2]
        thrust = self.m * (a * b3).sum(-1)
        err_w = torch.linalg.cross(b3, a / a.norm(dim=-1, keepdim=True))
        err_b = (R.transpose(-1, -2) @ err_w[..., None]).squeeze(-1)
        yaw_err = wrap_angle(ref.yaw - yaw_from_quat(s.quat))
        err_b = err_b + torch.stack((torch.zeros_like(yaw_err), torch.zeros_like(yaw_err), yaw_err), -1)
        moments = self.J * (self.katt * err_b - self.krate * s.omega)
        if self.nan_env is not None:
            thrust = thrust.clone()
            thrust[self.nan_env] = math.nan
        return Command(thrust=thrust, moments=moments)


@pytest.fixture(scope="module")
def geo_pair():
    from diffquad.control import registry

    return {n: (lambda n=n: registry.make_controller(n)) for n in ("geo", "geo-a")}


def _check_summary(path, names, experiment, trials):
    data = json.loads(path.read_text())
    assert SUMMARY_TOP <= set(data)
    assert data["experiment"] == experiment and data["num_trials"] == trials
    assert list(data["controllers"]) == list(names)
    for s in data["controllers"].values():
        assert SUMMARY_CTRL <= set(s)
        assert 0.0 <= s["success_rate"] <= 1.0 and s["n_trials"] == trials
        if s["success_rate"] > 0:
            assert s["pos_rmse_mean"] >= 0 and s["heading_err_mean_deg"] >= 0
    return data


@pytest.mark.parametrize("experiment", SCENARIOS)
def test_every_experiment_end_to_end(experiment, geo_pair, tmp_path):
    res = harness.evaluate(geo_pair, setting="clean", experiment=experiment, trajectory="random", num_trials=4, seed=3, duration=1.0)
    results.write_summary(tmp_path, res)
    data = _check_summary(tmp_path / "summary.json", geo_pair, experiment, 4)
    assert data["intensity"] is None and data["trajectory"] == "random"
    lines = (tmp_path / "trials.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:7] == list(results.TRIAL_COLUMNS)
    assert len(lines) == 1 + 2 * 4
    if experiment != "no":
        assert len(header) > 7  # the scenario's sampled values are in the CSV
    # paired comparison: every controller flew the same trajectories in the same wind
    a, b = (r.recording for r in res.controllers.values())
    assert torch.equal(a.pos_des, b.pos_des) and torch.equal(a.wind, b.wind)
    assert a.pos.shape == (101, 4, 3)


def test_same_seed_same_files_other_seed_differs(geo_pair, tmp_path):
    files = []
    for k, seed in enumerate((5, 5, 6)):
        res = harness.evaluate(geo_pair, setting="clean", experiment="wind", num_trials=3, seed=seed, duration=0.6)
        results.write_summary(tmp_path / str(k), res)
        files.append(((tmp_path / str(k) / "summary.json").read_bytes(), (tmp_path / str(k) / "trials.csv").read_bytes()))
    assert files[0] == files[1]
    assert files[0][0] != files[2][0] and files[0][1] != files[2][1]


def test_stacked_equals_one_simulator_per_controller(geo_pair):
    kw = {"experiment": "payload", "trajectory": "random", "num_trials": 3, "seed": 1, "duration": 0.6,
              "switch": {"window": (0.1, 0.5), "count": (1, 2), "min_gap": 0.1}}
    a = harness.evaluate(geo_pair, setting="clean", stack=True, **kw)
    b = harness.evaluate(geo_pair, setting="clean", stack=False, **kw)
    for n in geo_pair:
        ra, rb = a.controllers[n], b.controllers[n]
        torch.testing.assert_close(ra.recording.pos, rb.recording.pos, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(ra.pos_rmse, rb.pos_rmse, rtol=1e-5, atol=1e-8)
        assert torch.equal(ra.failed, rb.failed)


def test_diverging_trial_is_a_failure_and_the_run_finishes():
    ctrls = {"pd": lambda: PD(), "nan0": lambda: PD(nan_env=0)}
    res = harness.evaluate(ctrls, setting="clean", experiment="no", trajectory="circle", num_trials=3, seed=0, duration=0.5)
    bad, good = res.controllers["nan0"], res.controllers["pd"]
    assert bad.diverged.tolist() == [True, False, False]
    assert bad.failed.tolist() == [True, False, False]
    assert not good.failed.any()
    assert bad.summary["n_failed"] == 1 and bad.summary["success_rate"] == pytest.approx(2 / 3)
    # the other envs of the batch are untouched by the NaN env
    torch.testing.assert_close(bad.pos_rmse[1:], good.pos_rmse[1:])
    # every trial failed: summary means are None, JSON stays valid (null)
    huge = harness.evaluate({"pd": PD}, setting="clean", experiment="force", trajectory="hover", num_trials=2, seed=0, intensity=200.0, duration=1.0,
                            switch={"window": (0.1, 0.2), "count": (1, 1)})
    s = huge.controllers["pd"].summary
    assert s["success_rate"] == 0.0 and s["pos_rmse_mean"] is None
    json.dumps(results.jsonable(results.summary_dict(huge)), allow_nan=False)


def test_when2fail_stops_a_controller_below_the_threshold():
    kw = {"trajectory": "hover", "num_trials": 2, "seed": 0, "max_intensity": 100.0, "intensity_step": 50.0, "duration": 1.0,
              "switch": {"window": (0.1, 0.3), "count": (1, 1)}}  # force on from ≤ 0.3 s to the end
    res = harness.when2fail({"pd": PD}, setting="clean", experiment="force", **kw)
    assert res.intensities == [0.0, 50.0]  # 50 N on a 0.75 kg vehicle: all trials fail → stop there
    pts = res.curves["pd"]
    assert [p["intensity"] for p in pts] == [0.0, 50.0]
    assert pts[0]["success_rate"] == 1.0 and pts[1]["success_rate"] == 0.0
    data = results.when2fail_dict(res)
    assert {"experiment", "intensities", "controllers"} <= set(data)
    assert {"intensity", "success_rate", "pos_rmse_mean", "heading_err_mean_deg"} <= set(data["controllers"]["pd"][0])
    # threshold 0 never stops: every intensity is tested
    res0 = harness.when2fail({"pd": PD}, setting="clean", experiment="force", fail_threshold=0.0, **kw)
    assert res0.intensities == [0.0, 50.0, 100.0]


def test_when2fail_respects_the_scenario_intensity_range():
    res = harness.when2fail({"pd": PD}, setting="clean", experiment="uncertainty", trajectory="hover", num_trials=1, max_intensity=1.5, intensity_step=0.5,
                            duration=0.2)
    assert res.intensities == [0.0, 0.5]  # uncertainty needs I < 1


def test_delay_margin_batched_equals_sequential():
    trajs = ("hover", "circle")
    res = harness.delay_margin({"pd": PD}, setting="clean", seed=0, max_delay=0.02, e_th=0.5, duration=1.0, trajectories=trajs)
    assert res.delays == [0.0, 0.01, 0.02]
    nominal = QuadParams.preset("large_quad", 1)
    for tname in trajs:
        traj = harness.delay_trajectory(tname, 1, nominal, 0, 1.0)
        errs, tilts = [], []
        for k in range(3):
            sim = QuadSim(nominal, 0.01, disturbances=Disturbances(latency_steps=torch.tensor([k])))
            init = None
            if tname == "hover":
                init = QuadState.hover(nominal, pos=torch.full((1, 3), harness.HOVER_OFFSET / math.sqrt(3)))
            sim.reset(state=init)
            rec = fly(sim, PD(), traj, nominal, 1.0)
            errs.append(float(metrics.max_position_error(rec.pos, rec.pos_des)[0]))
            tilts.append(float(metrics.max_tilt_deg(rec.quat)[0]))
        assert res.max_err["pd"][tname] == pytest.approx(errs, rel=1e-5, abs=1e-6)
        assert res.max_tilt_deg["pd"][tname] == pytest.approx(tilts, rel=1e-4, abs=1e-3)
        k = res.first_fail["pd"][tname]
        k = len(res.delays) - 1 if k is None else k - 1
        assert res.tilt_at_margin("pd", tname) == (None if k < 0 else res.max_tilt_deg["pd"][tname][k])
        assert res.margins["pd"][tname] == metrics.delay_margin(errs, res.delays, 0.5)
    assert res.mean["pd"] == pytest.approx(sum(res.margins["pd"].values()) / 2)
    assert res.min["pd"] == min(res.margins["pd"].values())
    assert res.max_err["pd"]["hover"][0] == pytest.approx(harness.HOVER_OFFSET, abs=1e-5)  # starts 0.2 m off


class VerticalPD:
    """Altitude-only PD at thrust level, T = m (g − k_p z − k_d ż), zero moments: a level vehicle whose
    vertical loop near hover is linear, z̈ = (δT − d_z ż)/m with the thrust following its command through the
    motors' first-order lag (τ_m)."""

    name = "vpd"
    output_level = THRUST_MOMENTS
    dt = 0.01

    def __init__(self, kp, kd):
        self.kp, self.kd = kp, kd

    def reset(self, reference_params, env_ids=None):
        self.m = reference_params.mass

    def __call__(self, obs, ref):
        s = obs.state
        a = -self.kp * (s.pos[:, 2] - ref.pos[:, 2]) - self.kd * (s.vel[:, 2] - ref.vel[:, 2])
        return Command(thrust=self.m * (GRAVITY + a), moments=torch.zeros_like(s.pos))


def _linear_delay_margin(kp, kd, max_steps, dt=0.01, m=0.75, tau=0.01, drag=0.62):
    """Largest delay (s) at which the linearised, exactly discretised (zero-order hold) vertical loop of
    `VerticalPD` on large_quad is stable: spectral radius < 1 of the loop with d periods of pure delay.
    State (z, ż, δT); numpy only, independent of the simulator."""
    import numpy as np

    A = np.array([[0.0, 1.0, 0.0], [0.0, -drag / m, 1.0 / m], [0.0, 0.0, -1.0 / tau]])
    M = np.zeros((4, 4))
    M[:3, :3], M[2, 3] = A * dt, dt / tau
    E, term = np.eye(4), np.eye(4)
    for n in range(1, 40):  # exp(M): ‖M‖ ≈ 1, the series converges to machine precision
        term = term @ M / n
        E = E + term
    Phi, Gam, K = E[:3, :3], E[:3, 3], -m * np.array([kp, kd, 0.0])
    margin = None
    for d in range(max_steps + 1):
        C = np.zeros((3 + d, 3 + d))
        C[:3, :3] = Phi + (np.outer(Gam, K) if d == 0 else 0.0)
        if d:
            C[:3, 2 + d] = Gam  # the command of d periods ago acts now
            C[3, :3] = K
            for i in range(1, d):
                C[3 + i, 2 + i] = 1.0
        if max(abs(np.linalg.eigvals(C))) >= 1.0:
            return margin if margin is not None else 0.0
        margin = d * dt
    return margin


def test_delay_margin_known_values():
    """The harness's delay margin of a loop whose margin is known in closed form: `VerticalPD` at two gain
    pairs whose linearised discrete loops lose stability at 3 and 4 periods of delay (spectral radius
    0.973 → 1.025 and 0.984 → 1.016), so margins 0.02 s and 0.03 s. A 3 mm start offset keeps the flight
    linear (no thrust saturation), e_th 10 mm and 4 s let the unstable delays' growth cross the threshold."""
    gains = {"a": (200.0, 40.0), "b": (150.0, 30.0)}
    expect = {n: _linear_delay_margin(*g, max_steps=6) for n, g in gains.items()}
    assert expect == {"a": 0.02, "b": 0.03}
    res = harness.delay_margin({n: (lambda g=g: VerticalPD(*g)) for n, g in gains.items()}, setting="clean", max_delay=0.06,
                               e_th=0.01, duration=4.0, trajectories=("hover",), hover_offset=0.003)
    for n in gains:
        assert res.margins[n]["hover"] == pytest.approx(expect[n]), n
        k = round(expect[n] / 0.01)
        errs = res.max_err[n]["hover"]
        assert errs[: k + 1] == pytest.approx([0.003] * (k + 1), abs=1e-5)  # stable: the start offset is the max
        assert res.first_fail[n]["hover"] == k + 1 and errs[-1] > 0.1  # unstable from d* + 1 on
    # a threshold below the 0.2 m start offset fails at once; one above every error never does
    tight = harness.delay_margin({"pd": PD}, setting="clean", max_delay=0.02, e_th=0.1, duration=0.3, trajectories=("hover",))
    assert tight.margins["pd"]["hover"] == 0.0 and tight.first_fail["pd"]["hover"] == 0
    loose = harness.delay_margin({"pd": PD}, setting="clean", max_delay=0.02, e_th=100.0, duration=0.3, trajectories=("hover",))
    assert loose.margins["pd"]["hover"] == 0.02 and loose.first_fail["pd"]["hover"] is None
    data = results.delay_margin_dict(loose)
    assert data["e_th"] == 100.0 and set(data["controllers"]["pd"]) >= {"margins", "mean", "min"}


def test_tilt_at_margin_is_the_margin_flights_tilt(tmp_path):
    """`tilt_at_margin`: the largest tilt of the longest delay flown within e_th (the last one where none
    fails; None where the undelayed flight already fails); written to delay_margin.json and .csv and printed."""
    import csv

    res = harness.delay_margin({"pd": PD}, setting="clean", max_delay=0.02, e_th=100.0, duration=0.3,
                               trajectories=("hover", "circle"))
    tilts = {t: [10.0, 20.0, 170.0] for t in ("hover", "circle")}
    res.max_tilt_deg = {"pd": tilts}
    res.first_fail = {"pd": {"hover": 2, "circle": None}}
    assert res.tilt_at_margin("pd", "hover") == 20.0 and res.tilt_at_margin("pd", "circle") == 170.0
    res.first_fail["pd"]["hover"] = 0
    assert res.tilt_at_margin("pd", "hover") is None
    data = results.delay_margin_dict(res)
    assert data["controllers"]["pd"]["max_tilt_at_margin_deg"] == {"hover": None, "circle": 170.0}
    text = results.format_delay_margin(res)
    assert "largest tilt of the flight at the margin [deg]" in text
    assert text.splitlines()[-1].split() == ["pd", "—", "170"]
    results.write_delay_margin(tmp_path, res)
    with open(tmp_path / "delay_margin.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["max_tilt_deg"]) for r in rows if r["trajectory"] == "circle"] == [10.0, 20.0, 170.0]


@pytest.mark.parametrize("kw, msg", [
    ({"experiment": "gale"}, "allowed"), ({"trajectory": "spiral"}, "allowed"), ({"vehicle": "blimp"}, "allowed"),
    ({"num_trials": 0}, "num_trials"), ({"intensity": -1.0}, "intensity"), ({"duration": 0.0}, "duration"),
])
def test_bad_arguments_raise_value_error(kw, msg):
    args = {"experiment": "no", "trajectory": "hover", "num_trials": 1, "duration": 0.1} | kw
    with pytest.raises(ValueError, match=msg):
        harness.evaluate({"pd": PD}, setting="clean", **args)


def test_intensity_grid_and_seeds():
    assert harness.intensity_grid(2.0, 0.5) == [0.0, 0.5, 1.0, 1.5, 2.0]
    assert harness.intensity_grid(0.3, 0.1) == [0.0, 0.1, 0.2, 0.3]
    assert harness.intensity_grid(0.0, 1.0) == [0.0]
    assert harness.derive_seed(0, "trajectory") != harness.derive_seed(0, "scenario")
    assert harness.derive_seed(7, "sim") == harness.derive_seed(7, "sim")


def test_motor_noise_option_perturbs_the_flight_reproducibly():
    from diffquad.control.registry import make_controller

    ctl = {"geo": lambda: make_controller("geo")}
    quiet = harness.evaluate(ctl, setting="clean", experiment="no", trajectory="circle", num_trials=3, seed=1, duration=1.0)
    noisy = harness.evaluate(ctl, setting="clean", experiment="no", trajectory="circle", num_trials=3, seed=1, duration=1.0, motor_noise=50.0)
    again = harness.evaluate(ctl, setting="clean", experiment="no", trajectory="circle", num_trials=3, seed=1, duration=1.0, motor_noise=50.0)
    q, n = quiet.controllers["geo"].pos_rmse, noisy.controllers["geo"].pos_rmse
    assert (n > q).all()
    assert torch.equal(n, again.controllers["geo"].pos_rmse)


class CountingPD(PD):
    """PD that wants the trajectory (like MPC) and reports per-env counters, and can be closed."""

    name = "counting"

    def set_trajectory(self, traj):
        self.traj = traj

    def trial_stats(self):
        return {"calls": torch.full((self.m.shape[0],), float(self.calls))}

    def close(self):
        self.closed = True


@pytest.mark.parametrize("stack", [True, False])
def test_controller_hooks_trajectory_stats_and_close(tmp_path, stack):
    made = []

    def factory():
        made.append(CountingPD())
        return made[-1]

    res = harness.evaluate({"pd": PD, "counting": factory}, setting="clean", experiment="no", trajectory="circle", num_trials=3, seed=0, duration=0.5, stack=stack)
    c = made[0]
    assert isinstance(c.traj, harness.Trajectory) and c.traj.batch_size == 3  # the real trajectory, not a wrapper
    assert c.closed
    assert res.controllers["counting"].stats["calls"].tolist() == [50.0] * 3
    assert "calls" not in res.controllers["pd"].stats or res.controllers["pd"].stats["calls"].isnan().all()
    header, rows = results.trial_rows(res)
    assert "calls" in header
    col = header.index("calls")
    assert [r[col] for r in rows if r[0] == "counting"] == [50.0] * 3


def test_max_tilt_fails_a_delay_whose_flight_tilts_beyond_it(tmp_path):
    """`max_tilt`: a delay fails where its error exceeds e_th or its flight's largest tilt exceeds max_tilt,
    so the margin is the last delay before the first such one; the same flights otherwise (errors and tilts
    unchanged); recorded in the result, delay_margin.json, the CSV's failed column and the printed header;
    a bad value is refused naming it."""
    import csv

    kw = {"setting": "clean", "max_delay": 0.05, "e_th": 100.0, "duration": 1.0, "trajectories": ("hover", "circle")}
    plain = harness.delay_margin({"pd": PD}, **kw)
    assert plain.max_tilt is None and all(m == 0.05 for m in plain.margins["pd"].values())
    for tname in ("hover", "circle"):
        tilts = plain.max_tilt_deg["pd"][tname]
        assert max(tilts) > min(tilts) > 0
    limit = sorted(plain.max_tilt_deg["pd"]["circle"])[3]  # between the circle's tilts: some delays fail
    res = harness.delay_margin({"pd": PD}, max_tilt=limit, **kw)
    assert res.max_tilt == limit and res.max_err == plain.max_err and res.max_tilt_deg == plain.max_tilt_deg
    for tname in ("hover", "circle"):
        tilts = plain.max_tilt_deg["pd"][tname]
        bad = [k for k, a in enumerate(tilts) if a > limit]
        first = bad[0] if bad else None
        assert res.first_fail["pd"][tname] == first, tname
        assert res.margins["pd"][tname] == (0.05 if first is None else (res.delays[first - 1] if first else 0.0))
    assert res.first_fail["pd"]["circle"] is not None
    assert results.delay_margin_dict(res)["max_tilt"] == limit and results.delay_margin_dict(plain)["max_tilt"] is None
    assert f"tilt ≤ {limit:g}°" in results.format_delay_margin(res)
    results.write_delay_margin(tmp_path, res)
    with open(tmp_path / "delay_margin.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["trajectory"] == "circle"]
    assert [r["failed"] in ("1", "True") for r in rows] == [a > limit for a in plain.max_tilt_deg["pd"]["circle"]]
    for bad, msg in ((0.0, "max_tilt must be a finite number > 0"), (181.0, "max_tilt must be in (0, 180]")):
        with pytest.raises(harness.InputError, match=re.escape(msg)):
            harness.delay_margin({"pd": PD}, max_tilt=bad, **kw)
