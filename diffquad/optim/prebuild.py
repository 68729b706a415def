"""The comparison after a tuning search, compiled while the search runs.

With the compiled closed loop on (`TuneOptions.compile`, the default), the start-against-tuned comparison
(`diffquad.optim.compare.compare_tuning`) flies through its flight's cached period artifact (`fly(...,
compile="aoti")`, `diffquad.evaluation.artifact`: one AOTInductor library per flight shape and code version,
loaded by later processes without tracing). Gains are the artifact's inputs, never baked into it, so a
flight of the start gains in both slots has the key of the real one: `Prebuild` flies it in a second process
(spawned, one torch thread, lower priority) while the search runs on the first, so a run that finds no
artifact builds it on the otherwise idle core and a later run only loads it. Before the comparison the run
waits for that process (`Prebuild.wait`); where it failed, the comparison's own flight builds what is
missing. The numbers never depend on which process built the artifact (the same library either way) and
equal the eager loop's to float32 round-off (tests/test_tune_prebuild.py). The checkpoint selection
(`diffquad.optim.select`) flies eagerly: a second artifact would cost a second build for seconds saved.
`--no_compile` flies everything eagerly.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
import warnings
from collections.abc import Callable
from typing import Any

#: the closed loop of the after-search flights when the search is compiled
AFTER_SEARCH_COMPILE = "aoti"


def after_search_compile(compile_: bool | str) -> bool | str:
    """The `fly` path of a tuning run's comparison given its `TuneOptions.compile`."""
    return AFTER_SEARCH_COMPILE if compile_ else False


def _run(jobs: list[dict[str, Any]]) -> None:
    """The child: every job's `compare_gains` through the artifact (building what is missing), quietly."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops it; an interrupt is the parent's to handle
    try:
        os.nice(10)
    except OSError:
        pass
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    os.dup2(null, 2)
    os.close(null)
    import torch

    from diffquad.optim.compare import compare_gains

    torch.set_num_threads(1)
    for kw in jobs:
        compare_gains(**kw, compile=AFTER_SEARCH_COMPILE)


class Prebuild:
    """A spawned process flying `jobs` (keyword arguments of `compare_gains`, JSON-able or picklable) through
    the artifact, so that their artifacts exist when the parent needs them."""

    def __init__(self, jobs: list[dict[str, Any]]) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.proc = ctx.Process(target=_run, args=(jobs,), name="diffquad-prebuild")
        self.proc.start()
        self.started = time.perf_counter()

    @classmethod
    def start(cls, jobs: list[dict[str, Any]]) -> Prebuild | None:
        """`Prebuild(jobs)`, or None (with a warning) where the process cannot start (e.g. a job that does not
        pickle): the run's own flights then build what they need."""
        try:
            return cls(jobs)
        except Exception as e:  # noqa: BLE001 - the prebuild only saves time; the run goes on without it
            warnings.warn(f"could not start building the compiled after-search flights ({type(e).__name__}: "
                          f"{e}); the run builds them when it needs them", RuntimeWarning, stacklevel=2)
            return None

    def wait(self, say: Callable[[str], None] | None = None) -> dict[str, Any]:
        """Wait for the process (telling `say` when it is still building); returns {"ok", "waited_s",
        "built_s"}: whether it finished cleanly, the parent's wait and the process's lifetime (s)."""
        t0 = time.perf_counter()
        if self.proc.is_alive() and say is not None:
            say("building the comparison's compiled flight (once per code version, then cached)...")
        self.proc.join()
        return {"ok": self.proc.exitcode == 0, "waited_s": time.perf_counter() - t0,
                "built_s": time.perf_counter() - self.started}

    def stop(self) -> None:
        """End the process if it is still running (an interrupted or failed run)."""
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(5)


def jobs_of(opts: Any, info: Any, start: dict[str, Any]) -> list[dict[str, Any]]:
    """The after-search flight of tuning run `opts` (controller `info`, start gains `start` as a dict) with
    the start gains in both slots: the comparison's (none where `opts.compare_trials` is 0)."""
    from diffquad.evaluation.settings import SETTINGS
    from diffquad.optim.compare import report_seed

    if not opts.compare_trials:
        return []
    setting = opts.run.setting
    if SETTINGS.get(setting.name) == setting:  # a built-in setting by name (a Setting holds mappingproxies,
        setting = setting.name  # which do not pickle); another one as it is
    return [{"controller": info.name, "gain_sets": {"start": start, "tuned": start}, "setting": setting,
             "trajectory": opts.trajectory, "num_trials": opts.compare_trials, "seed": report_seed(opts.seed),
             "duration": opts.heldout_duration, "device": opts.device}]


__all__ = ["AFTER_SEARCH_COMPILE", "Prebuild", "after_search_compile", "jobs_of"]
