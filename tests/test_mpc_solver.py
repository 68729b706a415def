"""Tests of the CasADi NMPC core (classical/mpc/: model, config, codegen, solver).

Fast tests use the uncompiled solver (builds in < 1 s). The `slow` ones compile the C code once per session into
a temporary cache folder (≈ 10–25 s) and check the compiled solver, the cache hit and the fall-back.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from classical import mpc as M
from classical.mpc import MPCConfig, MPCSolver, preset_solver_kwargs

G = 9.81
LARGE_QUAD = preset_solver_kwargs("large_quad")  # the paper's Table I, from diffquad.core.params


# ---------------------------------------------------------------- independent numpy model (from the equations)


def _np_quat_mul(a, b):
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])


def _np_rotmat(q):
    """R(q) in the form 1 − 2(y² + z²), … (diffquad.core.rotation.quat_to_rotmat; RK4 stages see non-unit q)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _np_ode(x, u, m, J, arm, beta, kt, ktau, kd):
    v, q, om = x[3:6], x[6:10], x[10:13]
    s, c = arm * np.sin(beta), arm * np.cos(beta)
    Gm = np.array(
        [[1, 1, 1, 1], [s, -s, -s, s], [-c, -c, c, c], [ktau / kt, -ktau / kt, ktau / kt, -ktau / kt]]
    )
    T, *tau = Gm @ u
    R = _np_rotmat(q)
    drag = R @ np.diag(kd) @ R.T @ v
    acc = (T * R[:, 2] - drag) / m + np.array([0, 0, -G])
    qdot = 0.5 * _np_quat_mul(q, np.concatenate([[0.0], om]))
    Jm = np.diag(J)
    omdot = np.linalg.solve(Jm, np.asarray(tau) - np.cross(om, Jm @ om))
    return np.concatenate([v, acc, qdot, omdot])


def _np_rk4(x, u, dt, steps, **prm):
    h = dt / steps
    for _ in range(steps):
        k1 = _np_ode(x, u, **prm)
        k2 = _np_ode(x + h / 2 * k1, u, **prm)
        k3 = _np_ode(x + h / 2 * k2, u, **prm)
        k4 = _np_ode(x + h * k3, u, **prm)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


# ---------------------------------------------------------------------------------------------- fixtures


def _params(**over):
    return MPCSolver.pack_params(**{**LARGE_QUAD, **over})


def _hover_state(pos=(0.0, 0.0, 1.0)):
    x = np.zeros(13)
    x[0:3] = pos
    x[6] = 1.0
    return x


def _hover_problem(solver: MPCSolver, mass=LARGE_QUAD["mass"], pos=(0.0, 0.0, 1.0)):
    N = solver.N
    x_ref = np.tile(_hover_state(pos), (N + 1, 1))
    u_ref = np.full((N, 4), mass * G / 4)
    return x_ref, u_ref


@pytest.fixture(scope="module")
def fast_solver():
    """Uncompiled solver with the default structure (fatrop, N = 10)."""
    return MPCSolver(MPCConfig(codegen=False))


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("mpc_cache")


@pytest.fixture(scope="module")
def compiled_solver(cache_dir):
    """Compiled default solver, built once for this module into a fresh temporary cache."""
    before = M.build_counter()
    solver = MPCSolver(MPCConfig(cache_dir=str(cache_dir)))
    assert solver.library_path is not None, "code generation / compilation failed"
    assert solver.compiled_now and M.build_counter() == before + 1
    return solver


# -------------------------------------------------------------------------------------------------- model


@pytest.mark.parametrize("steps", [1, 3])
def test_rk4_matches_numpy(steps):
    rng = np.random.default_rng(1)
    x = rng.normal(size=13)
    x[6:10] /= np.linalg.norm(x[6:10])
    u = rng.uniform(0.5, 5.0, 4)
    prm = _params(mass=0.9, inertia_diag=(0.004, 0.006, 0.009), beta=0.7, drag=(0.3, 0.5, 0.8))
    dt = 0.05
    F = M.rk4_function(steps)
    got = np.asarray(F(x, u, prm, dt)).reshape(-1)
    want = _np_rk4(
        x,
        u,
        dt,
        steps,
        m=0.9,
        J=(0.004, 0.006, 0.009),
        arm=0.166,
        beta=0.7,
        kt=7.64e-6,
        ktau=1.07e-7,
        kd=np.array([0.3, 0.5, 0.8]),
    )
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_state_error_is_sign_invariant_and_zero_at_reference():
    e = M.state_error_function()
    rng = np.random.default_rng(2)
    x = rng.normal(size=13)
    x[6:10] /= np.linalg.norm(x[6:10])
    np.testing.assert_allclose(np.asarray(e(x, x)).reshape(-1), 0.0, atol=1e-15)
    xr = x.copy()
    xr[6:10] *= -1  # same attitude, other sign
    np.testing.assert_allclose(np.asarray(e(x, xr)).reshape(-1), 0.0, atol=1e-15)


def test_pack_params_layout():
    p = _params()
    assert p.shape == (M.N_PARAMS,)
    d = dict(zip(M.PARAM_NAMES, p, strict=True))
    assert d["mass"] == 0.75 and d["Jyy"] == 0.005 and d["kd_z"] == 0.62
    assert d["u_max"] == pytest.approx(7.64)


# ------------------------------------------------------------------------------------------------- solver


def test_hover_open_loop(fast_solver):
    x_ref, u_ref = _hover_problem(fast_solver)
    res = fast_solver.solve(_hover_state(), x_ref, u_ref, _params(), None)
    assert res.success
    np.testing.assert_allclose(res.u0, 0.75 * G / 4, rtol=1e-3)
    assert res.u_plan.shape == (10, 4) and res.x_plan.shape == (11, 13)
    np.testing.assert_allclose(res.x_plan, x_ref, atol=1e-6)


def test_hover_with_mismatched_feedforward(fast_solver):
    """u_ref off by 20 %: the position cost still pulls the first thrusts close to m g / 4."""
    x_ref, u_ref = _hover_problem(fast_solver)
    res = fast_solver.solve(_hover_state(), x_ref, 0.8 * u_ref, _params(), None)
    assert res.success
    assert np.all(np.abs(res.u0 / (0.75 * G / 4) - 1) < 0.1)


def test_mass_parameter_not_baked_in(fast_solver):
    for scale in (0.6, 1.5):
        m = 0.75 * scale
        x_ref, u_ref = _hover_problem(fast_solver, mass=m)
        res = fast_solver.solve(_hover_state(), x_ref, u_ref, _params(mass=m), None)
        assert res.success
        np.testing.assert_allclose(res.u0, m * G / 4, rtol=1e-3)
    # same feed-forward, heavier model: the MPC must ask for more thrust than the feed-forward
    x_ref, u_ref = _hover_problem(fast_solver)
    res = fast_solver.solve(_hover_state(), x_ref, u_ref, _params(mass=1.0), None)
    assert res.success and np.all(res.u0 > 0.75 * G / 4 * 1.05)


def test_thrust_limits_respected(fast_solver):
    x_ref, u_ref = _hover_problem(fast_solver, pos=(0.0, 0.0, 3.0))  # 2 m climb: saturates
    res = fast_solver.solve(_hover_state(), x_ref, u_ref, _params(u_max=2.5), None)
    assert res.success
    assert np.all(res.u_plan <= 2.5 + 1e-9) and np.all(res.u_plan >= -1e-9)
    assert res.u0.max() > 2.4


def _offset_step(solver):
    """A cold solve from a 0.3 m offset, then the plant state one interval later."""
    x_ref, u_ref = _hover_problem(solver)
    prm = _params()
    x0 = _hover_state((0.3, -0.2, 1.2))
    first = solver.solve(x0, x_ref, u_ref, prm, None)
    assert first.success
    dt = solver.config.horizon / solver.N
    x1 = np.asarray(M.rk4_function(4)(x0, first.u0, prm, dt)).reshape(-1)
    return x1, x_ref, u_ref, prm, first


def test_warm_start_fewer_iterations(fast_solver):
    x1, x_ref, u_ref, prm, first = _offset_step(fast_solver)
    cold = fast_solver.solve(x1, x_ref, u_ref, prm, None)
    warm = fast_solver.solve(x1, x_ref, u_ref, prm, first.warm)
    assert cold.success and warm.success
    assert warm.iterations < cold.iterations, (warm.iterations, cold.iterations)
    np.testing.assert_allclose(warm.u0, cold.u0, atol=1e-4)


def test_warm_start_is_shifted(fast_solver):
    _, _, _, _, first = _offset_step(fast_solver)
    ix, iu = fast_solver._ix, fast_solver._iu
    np.testing.assert_array_equal(first.warm.x[ix[:-1]], first.x_plan[1:])
    np.testing.assert_array_equal(first.warm.x[ix[-1]], first.x_plan[-1])
    np.testing.assert_array_equal(first.warm.x[iu[:-1]], first.u_plan[1:])
    assert first.warm_unshifted is not None
    np.testing.assert_array_equal(first.warm_unshifted.x[iu], first.u_plan)


def test_fractional_shift_interpolates_and_is_the_solver_shift_at_one():
    """`DecisionLayout.shift` at s = 1 is the one-interval shift (exact indexing); at s = 2.25 every stage
    sequence is a_{k+2.25}, linearly interpolated, held at the end; the x_0 bound multiplier is zeroed."""
    N = 4
    lay = M.DecisionLayout(N)
    rng = np.random.default_rng(0)
    warm = M.WarmStart(rng.normal(size=lay.n_w), rng.normal(size=lay.n_w), rng.normal(size=lay.n_g))
    one = lay.shift(warm, 1)
    xs, us, lg = warm.x[lay.ix], warm.x[lay.iu], warm.lam_g.reshape(N, M.NX)
    np.testing.assert_array_equal(one.x[lay.ix], np.concatenate([xs[1:], xs[-1:]]))
    np.testing.assert_array_equal(one.x[lay.iu], np.concatenate([us[1:], us[-1:]]))
    np.testing.assert_array_equal(one.lam_g.reshape(N, M.NX), np.concatenate([lg[1:], lg[-1:]]))
    np.testing.assert_array_equal(one.lam_x[lay.ix[0]], 0.0)
    np.testing.assert_array_equal(one.lam_x[lay.iu[0]], warm.lam_x[lay.iu[1]])
    frac = lay.shift(warm, 2.25)
    np.testing.assert_allclose(frac.x[lay.ix[0]], 0.75 * xs[2] + 0.25 * xs[3], rtol=1e-12)
    np.testing.assert_allclose(frac.x[lay.ix[2]], 0.75 * xs[4] + 0.25 * xs[4], rtol=1e-12)
    np.testing.assert_allclose(frac.x[lay.iu[1]], 0.75 * us[3] + 0.25 * us[3], rtol=1e-12)
    np.testing.assert_allclose(frac.x[lay.iu[0]], 0.75 * us[2] + 0.25 * us[3], rtol=1e-12)


@pytest.mark.parametrize("case", ["far_reference", "nan_x0", "inf_reference", "nan_params", "zero_quat"])
def test_absurd_inputs_fail_gracefully(fast_solver, case):
    x_ref, u_ref = _hover_problem(fast_solver)
    x0, prm = _hover_state(), _params()
    if case == "far_reference":
        x_ref[:, 0] += 1e4
    elif case == "nan_x0":
        x0[2] = np.nan
    elif case == "inf_reference":
        x_ref[3, 4] = np.inf
    elif case == "nan_params":
        prm[0] = np.nan
    elif case == "zero_quat":
        x0[6:10] = 0.0
    res = fast_solver.solve(x0, x_ref, u_ref, prm, None)
    assert not res.success
    assert np.all(np.isfinite(res.u0)) and np.all(np.isfinite(res.u_plan)) and np.all(np.isfinite(res.x_plan))
    assert np.all(np.isfinite(res.warm.x))
    # the solver remains usable afterwards, with the returned warm start too
    x_ref, u_ref = _hover_problem(fast_solver)
    ok = fast_solver.solve(_hover_state(), x_ref, u_ref, _params(), res.warm)
    assert ok.success


def test_iteration_limit_reports_failure():
    solver = MPCSolver(MPCConfig(codegen=False, max_iter=1))
    x_ref, u_ref = _hover_problem(solver)
    res = solver.solve(_hover_state((1.0, 1.0, 0.0)), x_ref, u_ref, _params(), None)
    assert not res.success and np.all(np.isfinite(res.u0))


def test_cache_key_structure_only():
    base = MPCSolver.__new__(MPCSolver)
    keys = {}
    for name, cfg in {
        "default": MPCConfig(),
        "horizon": MPCConfig(horizon=1.0, w_pos=(1.0, 1.0, 1.0), max_iter=7),
        "intervals": MPCConfig(intervals=20),
        "rk4": MPCConfig(rk4_steps_per_interval=2),
        "solver": MPCConfig(solver="sqpmethod"),
    }.items():
        base.config = cfg
        keys[name] = base.cache_key()
    assert keys["horizon"] == keys["default"]
    assert len({keys[k] for k in ("default", "intervals", "rk4", "solver")}) == 4


# ------------------------------------------------------------------------------------- compiled (slow)


@pytest.mark.slow
def test_compiled_hover_and_agreement(compiled_solver, fast_solver):
    x_ref, u_ref = _hover_problem(compiled_solver)
    res = compiled_solver.solve(_hover_state(), x_ref, u_ref, _params(), None)
    assert res.success
    np.testing.assert_allclose(res.u0, 0.75 * G / 4, rtol=1e-3)
    x1, x_ref, u_ref, prm, _ = _offset_step(compiled_solver)
    a = compiled_solver.solve(x1, x_ref, u_ref, prm, None)
    b = fast_solver.solve(x1, x_ref, u_ref, prm, None)
    assert a.success and b.success
    np.testing.assert_allclose(a.u_plan, b.u_plan, atol=1e-5)


@pytest.mark.slow
def test_compiled_mass_and_warm_start(compiled_solver):
    x_ref, u_ref = _hover_problem(compiled_solver, mass=1.2)
    res = compiled_solver.solve(_hover_state(), x_ref, u_ref, _params(mass=1.2), None)
    assert res.success
    np.testing.assert_allclose(res.u0, 1.2 * G / 4, rtol=1e-3)
    x1, x_ref, u_ref, prm, first = _offset_step(compiled_solver)
    cold = compiled_solver.solve(x1, x_ref, u_ref, prm, None)
    warm = compiled_solver.solve(x1, x_ref, u_ref, prm, first.warm)
    assert warm.iterations < cold.iterations


@pytest.mark.slow
def test_cache_hit_does_not_recompile(compiled_solver, cache_dir):
    before = M.build_counter()
    again = MPCSolver(MPCConfig(cache_dir=str(cache_dir), horizon=0.8, w_pos=(50.0, 50.0, 50.0)))
    assert M.build_counter() == before and not again.compiled_now
    assert again.library_path == compiled_solver.library_path
    assert again.build_time_s < 5.0
    # only the final library is left in the cache (temporary build files are moved / removed)
    assert sorted(p.name for p in cache_dir.iterdir()) == [compiled_solver.library_path.name]
    x_ref, u_ref = _hover_problem(again)
    assert again.solve(_hover_state(), x_ref, u_ref, _params(), None).success


def test_missing_compiler_falls_back(tmp_path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        solver = MPCSolver(MPCConfig(cache_dir=str(tmp_path), compiler="no-such-compiler-xyz"))
    assert solver.library_path is None
    assert any("uncompiled" in str(w.message) for w in caught)
    x_ref, u_ref = _hover_problem(solver)
    res = solver.solve(_hover_state(), x_ref, u_ref, _params(), None)
    assert res.success
    np.testing.assert_allclose(res.u0, 0.75 * G / 4, rtol=1e-3)


def test_default_cache_dir_env(monkeypatch, tmp_path):
    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path / "c"))
    assert M.default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("DIFFQUAD_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert M.default_cache_dir() == tmp_path / "xdg" / "diffquad" / "mpc"


_BUILD_SCRIPT = """
import sys, numpy as np
from classical.mpc import MPCConfig, MPCSolver, preset_solver_kwargs
s = MPCSolver(MPCConfig(intervals=2, solver="sqpmethod", hessian="gauss-newton", cache_dir=sys.argv[1]))
assert s.library_path is not None
x = np.zeros(13); x[6] = 1.0
p = MPCSolver.pack_params(0.75, (0.0047, 0.005, 0.0074), 0.166, 0.7853981633974483, 7.64e-6, 1.07e-7,
                          0.62, 0.0, 7.64)
r = s.solve(x, np.tile(x, (3, 1)), np.full((2, 4), 0.75 * 9.81 / 4), p, None)
assert r.success and abs(r.u0[0] - 0.75 * 9.81 / 4) < 1e-6
"""


@pytest.mark.slow
def test_concurrent_builds_share_one_library(tmp_path):
    """Two processes building the same (small) solver at once: both work, one intact library remains."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _BUILD_SCRIPT, str(tmp_path)],
            env=env,
            cwd=tmp_path,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    files = sorted(tmp_path.iterdir())
    assert len(files) == 1 and files[0].suffix == ".so", files
    # a third process loads it without compiling
    subprocess.run([sys.executable, "-c", _BUILD_SCRIPT, str(tmp_path)], env=env, cwd=tmp_path, check=True)
