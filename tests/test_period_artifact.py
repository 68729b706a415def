"""The closed loop's period as one exported graph (`diffquad.evaluation.period_graph`) and its on-disk artifact
cache (`diffquad.evaluation.artifact`, `fly(..., compile="aoti")`).

The traced period runs here through the exported program itself (no AOTInductor compile, which takes minutes
on one core); `DIFFQUAD_TEST_AOTI=1` also builds and loads a real artifact (≈ 3–5 min on one core).
"""

import json
import os
import warnings
from pathlib import Path

import pytest
import torch

from diffquad import Disturbances, QuadParams, QuadSim
from diffquad.control.allocation import Allocator
from diffquad.control.registry import make_controller
from diffquad.control.sensors import SensorNoise
from diffquad.evaluation import artifact
from diffquad.evaluation import period_graph as pg
from diffquad.evaluation import slots as sl
from diffquad.evaluation.closed_loop import fly
from diffquad.trajectories import make_trajectory

B = 4
NOISE = SensorNoise(accel=0.05, gyro=0.005, rotor=1.0)


def _setup(name="geo", controller=None):
    """Simulator (force, latency 0/1, motor noise), controller, trajectory and reference of B envs."""
    p = QuadParams.large_quad(batch=B)
    traj = make_trajectory("random", B, generator=torch.Generator().manual_seed(0))
    force = 0.3 * torch.randn(B, 3, generator=torch.Generator().manual_seed(2))
    d = Disturbances(force=force, latency_steps=torch.arange(B) % 2, motor_noise_std=5.0)
    sim = QuadSim(p, disturbances=d, generator=torch.Generator().manual_seed(3))
    return sim, controller if controller is not None else make_controller(name), traj, p


def _eager(duration):
    sim, ctrl, traj, p = _setup()
    return fly(sim, ctrl, traj, p, duration, sensor_noise=NOISE, sensor_generator=torch.Generator().manual_seed(1))


def _roots_after_first_period(sim, ctrl, traj, p):
    ctrl.reset(p)
    roots = pg.roots_of(sim, ctrl, Allocator(p), traj(sim.t), NOISE, torch.Generator().manual_seed(1))
    specs = []
    with pg.record_draws(pg.generator_paths(roots, sl.walk(roots)), specs):
        pg.one_period(roots)
    roots["ref"] = traj(sim.t)
    return roots, specs


def test_exported_period_flies_as_the_eager_loop():
    """Trace once, then fly 1 s through the exported graph: positions and commands as the eager `fly` to
    float32 round-off, the same noise (sensors, motors) drawn outside the graph, the objects left as eager."""
    ref = _eager(1.0)
    sim, ctrl, traj, p = _setup()
    pos, cmds = [sim.state.pos], []
    with sim.traced_steps():
        roots, specs = _roots_after_first_period(sim, ctrl, traj, p)
        assert [s[0] for s in specs] == ["randn"] * 4  # accel, gyro, rotor sensors; motor noise
        pos.append(sim.state.pos)
        ep, layout, _ = pg.trace(roots, specs)
        assert sim.steps == 1 and not isinstance(sim.state.pos, torch._subclasses.FakeTensor)
        run = pg.Runner(roots, layout, pg.boxed(ep.module()))
        for _ in range(99):
            cmds.append(run.period(traj(sim.t)))
            pos.append(sim.state.pos)
    assert sim.steps == 100 and sim._head is None
    err = (torch.stack(pos) - ref.pos).abs().max()
    assert 0 <= err < 1e-5
    assert (torch.stack(cmds) - ref.command[1:]).abs().max() < 1e-2


def _stack_setup():
    """geo and indi-a stacked on B envs each (indi-a's state holds tuples of tensors), force, latency, noise."""
    from diffquad.evaluation.stacking import StackedController

    p = QuadParams.large_quad(batch=2 * B)
    traj = make_trajectory("random", 2 * B, generator=torch.Generator().manual_seed(0))
    force = 0.3 * torch.randn(2 * B, 3, generator=torch.Generator().manual_seed(2))
    d = Disturbances(force=force, latency_steps=torch.arange(2 * B) % 2, motor_noise_std=5.0)
    sim = QuadSim(p, disturbances=d, generator=torch.Generator().manual_seed(3))
    return sim, StackedController([make_controller("geo"), make_controller("indi-a")], B), traj, p


def test_the_artifact_runner_flies_the_runner_s_periods_bit_for_bit():
    """`artifact.ArtifactRunner` (what a loaded artifact flies with: bookkeeping worked out once) against
    `Runner` on one exported program: the same commands and every tensor of the flight's objects the same."""
    flights, traced = [], None
    for cls in (pg.Runner, artifact.ArtifactRunner):
        sim, ctrl, traj, p = _stack_setup()
        with sim.traced_steps():
            roots, specs = _roots_after_first_period(sim, ctrl, traj, p)
            traced = traced or pg.trace(roots, specs)
            run = cls(roots, traced[1], pg.boxed(traced[0].module()))
            cmds = [run.period(traj(sim.t)) for _ in range(30)]
        assert sim.steps == 31
        flights.append((cmds, sl.walk(roots), ctrl.controllers[1]._prev_F))
    (c0, w0, f0), (c1, w1, f1) = flights
    assert isinstance(f1, tuple) and all(torch.equal(a, b) for a, b in zip(f0, f1))
    assert all(torch.equal(a, b) for a, b in zip(c0, c1))
    assert w0.paths == w1.paths and w0.structure == w1.structure
    assert all(torch.equal(a, b) for a, b in zip(w0.tensors_per_path(), w1.tensors_per_path()))


class _CountingGeo:
    """geo with a Python counter that changes every period: a graph would freeze it."""

    def __init__(self):
        self.inner = make_controller("geo")
        self.name, self.output_level, self.dt = "counting", self.inner.output_level, self.inner.dt
        self.calls = 0

    def reset(self, reference_params, env_ids=None):
        self.inner.reset(reference_params, env_ids)

    def __call__(self, obs, ref):
        self.calls += 1
        return self.inner(obs, ref)


def test_python_state_that_changes_is_not_captured_and_the_flight_goes_on_eagerly(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))
    sim, ctrl, traj, p = _setup(controller=_CountingGeo())
    with sim.traced_steps():
        roots, specs = _roots_after_first_period(sim, ctrl, traj, p)
        with pytest.raises(pg.NotCapturable, match="calls"):
            pg.trace(roots, specs)
    artifact._failed.discard("_CountingGeo")
    ref = _eager(0.3)
    sim, ctrl, traj, p = _setup(controller=_CountingGeo())
    with pytest.warns(RuntimeWarning, match="_CountingGeo is not available"):
        rec = fly(sim, ctrl, traj, p, 0.3, sensor_noise=NOISE, sensor_generator=torch.Generator().manual_seed(1),
                  compile="aoti")
    assert torch.equal(rec.pos, ref.pos) and ctrl.calls == 30
    assert not list(tmp_path.rglob("*.pt2"))


def test_artifact_key_follows_what_changes_the_graph_and_a_mismatch_is_never_loaded(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))
    sim, ctrl, traj, p = _setup()
    with sim.traced_steps():
        roots, specs = _roots_after_first_period(sim, ctrl, traj, p)
        parts = artifact.key_parts(roots, specs)
        key = artifact.key_of(parts)
        assert artifact.key_of(artifact.key_parts(roots, specs)) == key  # deterministic
        assert set(parts["code"]) >= {"diffquad", "classical"}
        for change in ("gains", "batch", "dtype"):
            other = _setup()
            if change == "gains":  # new gain values, same graph
                other[1].gains.kx = other[1].gains.kx * 2
            with other[0].traced_steps():
                o = _setup_roots(other, change)
                same = artifact.key_of(artifact.key_parts(*o)) == key
            assert same == (change == "gains"), change
    d = artifact.cache_dir()
    d.mkdir(parents=True)
    (d / f"{key}.pt2").write_bytes(b"not a package")
    stale = dict(json.loads(json.dumps(parts, default=str)), torch="0.0")
    (d / f"{key}.json").write_text(json.dumps({"key": stale, "layout": {}}))
    assert artifact._load(key, parts) is None  # its record names another key: never loaded


def test_the_saved_key_is_the_key_a_later_process_computes(tmp_path, monkeypatch):
    """AOTInductor adds entries to the inductor options it is given: the build passes a copy, so the key
    saved beside the package is the one the next process computes (else every process would rebuild)."""
    import torch._inductor

    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))

    def fake_compile(ep, package_path, inductor_configs):
        inductor_configs["aot_inductor.package"] = True  # what torch 2.13 does to the dict
        open(package_path, "wb").write(b"package")

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", fake_compile)
    monkeypatch.setattr(artifact, "_open", lambda pkg: "loaded")
    sim, ctrl, traj, p = _setup()
    with sim.traced_steps():
        roots, specs = _roots_after_first_period(sim, ctrl, traj, p)
        parts = artifact.key_parts(roots, specs)
        key = artifact.key_of(parts)
        configs = dict(parts["inductor"])
        artifact._build(roots, specs, key, parts)
        again = artifact.key_parts(roots, specs)
    assert artifact.key_of(again) == key and parts["inductor"] == configs
    hit = artifact._load(key, again)
    assert hit is not None and hit[1] == "loaded"


def _setup_roots(setup, change):
    sim, ctrl, traj, p = setup
    if change == "batch":
        sim, ctrl, traj, p = _resized(B + 1)
    elif change == "dtype":
        sim, ctrl, traj, p = _resized(B, torch.float64)
    return _roots_after_first_period(sim, ctrl, traj, p)


def _resized(n, dtype=torch.float32):
    p = QuadParams.large_quad(batch=n).to(dtype=dtype)
    traj = make_trajectory("random", n, generator=torch.Generator().manual_seed(0), dtype=dtype)
    d = Disturbances(force=torch.zeros(n, 3, dtype=dtype), latency_steps=torch.arange(n) % 2, motor_noise_std=5.0)
    ctrl = make_controller("geo", dtype=dtype)
    return QuadSim(p, disturbances=d, generator=torch.Generator().manual_seed(3)), ctrl, traj, p


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("DIFFQUAD_TEST_AOTI") != "1", reason="set DIFFQUAD_TEST_AOTI=1 (minutes)")
def test_aoti_artifact_is_built_once_then_loaded_without_tracing(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))
    ref = _eager(1.0)
    for build in (True, False):
        if not build:
            artifact._loaded.clear()
            monkeypatch.setattr(pg, "trace", lambda *a, **k: pytest.fail("traced again"))
        sim, ctrl, traj, p = _setup()
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            rec = fly(sim, ctrl, traj, p, 1.0, sensor_noise=NOISE,
                      sensor_generator=torch.Generator().manual_seed(1), compile="aoti")
        assert (rec.pos - ref.pos).abs().max() < 1e-4
        assert len(list(tmp_path.rglob("*.pt2"))) == 1


def test_run_config_takes_the_compile_modes_and_names_a_bad_one():
    from diffquad.evaluation.config import InputError
    from diffquad.evaluation.resolve import Overrides, resolve

    for mode in (False, True, "aoti"):
        assert resolve("clean", overrides=Overrides(compile=mode)).compile == mode
    with pytest.raises(InputError, match=r"compile must be one of .*'aoti'.*got 'inductor'"):
        resolve("clean", overrides=Overrides(compile="inductor"))


def test_first_line_names_the_error_type_and_cuts_its_message():
    from diffquad.core.checks import first_line

    e = RuntimeError("  backend exploded\nTraceback follows\nmore  ")
    assert first_line(e) == "RuntimeError: backend exploded"
    assert first_line(ValueError("x" * 500), limit=10) == "ValueError: " + "x" * 10
    assert first_line(KeyError()) == "KeyError: "


def test_one_controller_is_fused_a_stack_is_not_and_the_variable_overrides_both(monkeypatch):
    monkeypatch.delenv("DIFFQUAD_AOTI_MAX_FUSION", raising=False)
    dyn = {"cpp.dynamic_threads": True}
    assert artifact.inductor_configs(stacked=True) == dyn
    assert artifact.inductor_configs(stacked=False) == {**dyn, "max_fusion_size": artifact.FUSED}
    sim, ctrl, traj, p = _stack_setup()
    with sim.traced_steps():
        roots, specs = _roots_after_first_period(sim, ctrl, traj, p)
        assert artifact.key_parts(roots, specs)["inductor"] == dyn
    monkeypatch.setenv("DIFFQUAD_AOTI_MAX_FUSION", "64")
    for stacked in (True, False):
        assert artifact.inductor_configs(stacked) == {**dyn, "max_fusion_size": 64}
    for bad in ("0", "-3", "many"):
        monkeypatch.setenv("DIFFQUAD_AOTI_MAX_FUSION", bad)
        with pytest.raises(ValueError, match=f"got '{bad}'"):
            artifact.inductor_configs(False)


def _fake_artifacts(monkeypatch, tmp_path):
    """AOTInductor replaced by the exported program itself (its compile takes minutes): a 'package' file
    per build, opened as the program that build traced."""
    import torch._inductor

    monkeypatch.setenv("DIFFQUAD_CACHE", str(tmp_path))
    monkeypatch.setenv("DIFFQUAD_AOTI_SCALARIZE", "0")
    programs = {}

    def fake_compile(ep, package_path, inductor_configs):
        Path(package_path).write_bytes(b"package")
        programs["built"] = ep.module()

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", fake_compile)
    monkeypatch.setattr(artifact, "_open", lambda pkg: pg.boxed(programs["built"]))
    eager = []
    real = pg.one_period
    monkeypatch.setattr(pg, "one_period", lambda roots: eager.append(1) or real(roots))
    return eager


def test_a_later_flight_flies_its_first_period_through_the_artifact(tmp_path, monkeypatch):
    """The first flight flies period 0 eagerly and records that its artifact serves it; the next flight of
    the same objects flies every period through the artifact, with the eager flight's noise and positions,
    and leaves the state that reset returned as it was."""
    eager = _fake_artifacts(monkeypatch, tmp_path)
    ref = _eager(0.3)
    eager.clear()
    recs = []
    for flight in range(2):
        sim, ctrl, traj, p = _setup()
        start = sim.state
        before = start.pos.clone(), start.vel.clone()
        recs.append(fly(sim, ctrl, traj, p, 0.3, sensor_noise=NOISE,
                        sensor_generator=torch.Generator().manual_seed(1), compile="aoti"))
        assert len(eager) == (2 if flight == 0 else 0), flight  # the eager period 0 and the trace's
        eager.clear()
        assert len(list(tmp_path.rglob("*.first.json"))) == 1 and sim.steps == 30
        assert torch.equal(start.pos, before[0]) and torch.equal(start.vel, before[1])
    for rec in recs:
        assert (rec.pos - ref.pos).abs().max() < 1e-5 and (rec.command - ref.command).abs().max() < 1e-2
        assert torch.equal(rec.pos_des, ref.pos_des) and torch.equal(rec.t, ref.t)


def test_a_first_period_that_changes_python_state_stays_eager(tmp_path, monkeypatch):
    """indi-a sets its filter up on its first call: no record, every flight's first period eager; and a
    record that does not fit the objects is not used."""
    eager = _fake_artifacts(monkeypatch, tmp_path)
    for _ in range(2):
        sim, ctrl, traj, p = _setup("indi-a")
        fly(sim, ctrl, traj, p, 0.05, sensor_noise=NOISE, sensor_generator=torch.Generator().manual_seed(1),
            compile="aoti")
    assert len(eager) == 3 and not list(tmp_path.rglob("*.first.json"))  # 2 flights' period 0, 1 trace
    sim, ctrl, traj, p = _setup()
    with sim.traced_steps():
        ctrl.reset(p)
        roots = pg.roots_of(sim, ctrl, Allocator(p), traj(sim.t), NOISE, torch.Generator().manual_seed(1))
        walked = sl.walk(roots)
        with pytest.raises(pg.NotCapturable, match="holds another tensor"):
            pg.unique_inputs(walked, [0] * len(walked.paths), 1)


def test_the_code_key_is_the_source_the_process_imported(tmp_path):
    """A source file edited after `import diffquad` does not change the running process's code hash (its
    artifacts are keyed by the code it runs); a process started after the edit hashes the edited source."""
    import shutil
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    shutil.copytree(root / "diffquad", tmp_path / "diffquad", ignore=shutil.ignore_patterns("__pycache__"))
    edited = tmp_path / "diffquad" / "core" / "params.py"
    script = ("import sys, pathlib, diffquad.evaluation.artifact as a\n"
              "if sys.argv[1] == 'edit':\n"
              f"    p = pathlib.Path({str(edited)!r}); p.write_text(p.read_text() + '\\n# edited\\n')\n"
              "print(a._package_hash('diffquad'))\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}

    def run(arg):
        out = subprocess.run([sys.executable, "-c", script, arg], env=env, cwd=tmp_path, capture_output=True,
                             text=True, timeout=120, check=True)
        return out.stdout.strip()

    pristine = run("read")
    during = run("edit")  # imported, then the file edited, then the first hash asked for
    after = run("read")
    assert during == pristine  # the process keys its artifacts by the code it imported
    assert after != pristine  # a process started after the edit sees it
