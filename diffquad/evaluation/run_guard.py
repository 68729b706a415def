"""Guards of a command-line run (`eval/run.py`, `train/xadap.py`, `train/tune_gains.py`): its input errors, its
output folder and its interrupts.

* `OneLineParser`: an `argparse.ArgumentParser` whose errors are one line on stderr and exit status 2.
* `probe_writable(path, flag)`: can a file be created at `path` (its folder, or the nearest existing parent
  where the folder does not exist yet)? A probe file is created and removed; `GuardError` naming the flag
  otherwise. `check_device(spec, flag)`: a torch device that exists here.
* `RunLock` / `claim_folder`: a run folder one run owns. The lock is `fcntl.flock` on `LOCK_NAME` in the folder,
  so it dies with its process (no stale locks); a second run into a held folder is refused, and so is a
  folder that already holds another run's files (nothing of two runs is ever mixed).
* `atomic_write_bytes` / `atomic_torch_save`: a file appears whole or not at all (temporary file + `os.replace`).
* `handle_signals` / `deferred` / `Interrupted`: SIGINT (Ctrl-C) and SIGTERM raise `KeyboardInterrupt`; inside
  `deferred()` the first one is only recorded and raised at the next `check()` (a safe point, e.g. between two
  PPO iterations); a second one raises at once. Code that kept partial results raises `Interrupted(what was
  kept)`; the CLIs (`cli_main`) print `interrupt_message` (one line) and exit with `EXIT_INTERRUPTED` (130).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import functools
import io
import os
import re
import signal
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Self

#: exit status of an interrupted run (128 + SIGINT, the shell's convention); bad input exits 2
EXIT_INTERRUPTED = 130
#: the lock file of a run folder (held with fcntl.flock while the run lives; it holds the owner's pid)
LOCK_NAME = ".run.lock"


class GuardError(ValueError):
    """Bad output path, a folder in use or holding another run's files, a bad device (the CLI exits 2)."""


# ---------------------------------------------------------------------- one-line CLI errors
class OneLineParser(argparse.ArgumentParser):
    """Errors are `prog: error: message (see --help)` on one line (no usage dump), exit status 2. A library
    message naming a field that is also a flag ("num_envs must …", "Config.wind_prob must …") names the flag."""

    def error(self, message: str):  # type: ignore[override]
        flags = {s for a in self._actions for s in a.option_strings}

        def flag(m: re.Match) -> str:
            name = f"--{m.group(2)}"
            return name if name in flags and not m.string[:m.start()].endswith("-") else m.group(0)

        text = re.sub(r"\b([A-Z]\w*\.)?([a-z][a-z0-9_]*)(?= must\b)", flag, " ".join(str(message).split()))
        self.exit(2, f"{self.prog}: error: {text} (see --help)\n")


# ---------------------------------------------------------------------- paths and devices
def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def probe_writable(path: str | os.PathLike, flag: str, *, folder: bool = True) -> Path:
    """Check that `path` (a folder if `folder`, else a file whose parent folder is checked) can be written,
    creating and removing a probe file in it or, where it does not exist yet, in its nearest existing parent
    (the one its creation would start from). Returns `Path(path)`; `GuardError` naming `flag` otherwise."""
    if str(path).strip() == "":
        raise GuardError(f"{flag} is empty; give a {'folder' if folder else 'file'} path")
    p = Path(path)
    if folder and p.exists() and not p.is_dir():
        raise GuardError(f"{flag} {str(p)!r} exists and is not a folder")
    if not folder and p.is_dir():
        raise GuardError(f"{flag} {str(p)!r} is a folder; give a file path (e.g. {str(p / 'gains.json')!r})")
    base = _nearest_existing(p if folder else p.parent)
    if not base.is_dir():
        raise GuardError(f"{flag} {str(p)!r}: {str(base)!r} is a file, not a folder")
    try:
        fd, tmp = tempfile.mkstemp(dir=base, prefix=".probe-", suffix=".tmp")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise GuardError(f"{flag} {str(p)!r}: cannot write into {str(base)!r} "
                         f"({e.strerror or errno.errorcode.get(e.errno, e)})") from None
    return p


def available_memory() -> int | None:
    """MemAvailable of /proc/meminfo in bytes (None where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_device(spec: str, flag: str = "--device"):
    """`torch.device(spec)` if a tensor can be made on it here, else `GuardError` listing what is allowed."""
    import torch

    allowed = "cpu" + (", cuda, cuda:<index>" if torch.cuda.is_available() else "")
    try:
        dev = torch.device(spec)
    except (RuntimeError, ValueError, TypeError):
        raise GuardError(f"{flag}: invalid device {spec!r}; allowed: {allowed}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise GuardError(f"{flag} {spec}: CUDA is not available here; allowed: {allowed}")
    try:
        torch.empty(1, device=dev)
    except (RuntimeError, AssertionError) as e:
        raise GuardError(f"{flag} {spec}: not usable ({str(e).splitlines()[0] if str(e) else type(e).__name__}); "
                         f"allowed: {allowed}") from None
    return dev


# ---------------------------------------------------------------------- the run folder's lock
class RunLock:
    """An exclusive `fcntl.flock` on `path` (created if missing), released with `release()` or when the
    process ends. `acquire` raises `GuardError` naming `what` and the holder's pid if another run holds it."""

    def __init__(self, path: str | os.PathLike, what: str):
        self.path, self.what, self.fd = Path(path), what, None

    def acquire(self) -> Self:
        import fcntl

        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise GuardError(f"{self.what} is in use by another run (pid {holder}); wait for it to end or give "
                             "another path") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd
        return self

    def release(self, remove: bool = False) -> None:
        if self.fd is None:
            return
        if remove:
            with contextlib.suppress(OSError):
                self.path.unlink()
        os.close(self.fd)  # closing the descriptor drops the flock
        self.fd = None

    def __enter__(self) -> Self:
        return self.acquire() if self.fd is None else self

    def __exit__(self, *exc) -> None:
        self.release()


def folder_files(folder: Path) -> list[str]:
    """Names in `folder` other than its lock file, sorted."""
    return sorted(n for n in os.listdir(folder) if n != LOCK_NAME)


def is_training_folder(folder: Path) -> bool:
    """Does `folder` hold an xadap training run (train/xadap.py: phase1/, phase2/, or a summary.json with a
    training config)?"""
    import json

    folder = Path(folder)
    if (folder / "phase1").is_dir() or (folder / "phase2").is_dir():
        return True
    try:
        return "config" in json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError, TypeError):
        return False


def claim_folder(path: str | os.PathLike, flag: str = "--out", *, allow_existing=None) -> tuple[RunLock, bool]:
    """Create (if needed) and lock the run folder `path`; (lock, whether this call created the folder).
    A folder that already holds files (other than the lock) is refused with `GuardError`, unless
    `allow_existing(folder)` returns True (e.g. a training run continued with --resume); so is a folder
    another run holds. On refusal nothing is left behind (a folder this call created is removed)."""
    folder = probe_writable(path, flag)
    created = not folder.exists()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise GuardError(f"{flag} {str(folder)!r}: cannot create it ({e.strerror})") from None
    lock = RunLock(folder / LOCK_NAME, f"{flag} {str(folder)!r}")
    had_lock_file = (folder / LOCK_NAME).exists()
    try:
        lock.acquire()
        files = folder_files(folder)
        if files and not (allow_existing is not None and allow_existing(folder)):
            kind = "an xadap training run" if is_training_folder(folder) else "the files of an earlier run"
            shown = ", ".join(files[:4]) + (", …" if len(files) > 4 else "")
            raise GuardError(f"{flag} {str(folder)!r} already holds {kind} ({shown}); a run writes into a folder "
                             "of its own: give a new --out")
    except BaseException:
        if lock.fd is not None:
            lock.release(remove=created or not had_lock_file)
        if created:
            remove_if_empty(folder)
        raise
    return lock, created


def remove_if_empty(folder: Path, lock: RunLock | None = None) -> bool:
    """Remove `folder` if it holds nothing but its lock file (releasing `lock`); True if removed."""
    folder = Path(folder)
    if not folder.is_dir() or folder_files(folder):
        return False
    if lock is not None:
        lock.release(remove=True)
    with contextlib.suppress(OSError):
        (folder / LOCK_NAME).unlink()
    with contextlib.suppress(OSError):
        folder.rmdir()
        return True
    return False


# ---------------------------------------------------------------------- atomic files
def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """`diffquad.evaluation.results.atomic_write_bytes` (temporary file in the same folder, fsync, os.replace)."""
    from diffquad.evaluation.results import atomic_write_bytes as write

    return write(path, data)


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """`torch.save(obj)` to `path`, whole or not at all."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue())


# ---------------------------------------------------------------------- interrupts
class Interrupted(KeyboardInterrupt):
    """An interrupt after which the run kept what it had finished; `str(e)` says what and where."""


_state = {"deferring": 0, "requested": None}


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return str(signum)


def _handler(signum, frame) -> None:
    name = _signal_name(signum)
    if _state["deferring"] and _state["requested"] is None:
        _state["requested"] = name  # raised at the next check()
        return
    _state["requested"] = name
    raise KeyboardInterrupt(name)


@contextlib.contextmanager
def handle_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise `KeyboardInterrupt` (or are deferred, see `deferred`) while inside; the old
    handlers come back afterwards. A no-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    _state["requested"] = None
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Inside, the first SIGINT/SIGTERM is recorded, not raised: call `check()` at safe points."""
    _state["deferring"] += 1
    try:
        yield
    finally:
        _state["deferring"] -= 1


def requested() -> str | None:
    """The signal received inside `deferred()` and not yet raised (None: none)."""
    return _state["requested"]


def check() -> None:
    """Raise `KeyboardInterrupt` if a deferred signal is pending."""
    if _state["requested"] is not None and _state["deferring"]:
        raise KeyboardInterrupt(_state["requested"])


def interrupt_message(prog: str, e: BaseException, nothing: str = "nothing was finished, nothing written") -> str:
    """The one line an interrupted CLI prints."""
    sig = _state["requested"] or "SIGINT"
    kept = str(e) if isinstance(e, Interrupted) and str(e) else nothing
    return f"{prog}: interrupted ({sig}): {kept}"


def exit_interrupted(prog: str, e: BaseException, nothing: str = "nothing was finished, nothing written") -> int:
    print(interrupt_message(prog, e, nothing), file=sys.stderr, flush=True)
    return EXIT_INTERRUPTED


def cli_main(prog: str):
    """Decorator of a CLI's `main(argv)`: SIGINT/SIGTERM handled (`handle_signals`) for the whole run, and an
    interrupt that `main` does not handle itself ends in one line and `EXIT_INTERRUPTED`."""
    def wrap(main):
        @functools.wraps(main)
        def guarded(argv: list[str] | None = None) -> int:
            with handle_signals():
                try:
                    return main(argv)
                except KeyboardInterrupt as e:
                    return exit_interrupted(prog, e)

        return guarded

    return wrap


def since_process_start() -> float | None:
    """Wall seconds since this process started (Linux: from /proc, 10-ms resolution; None elsewhere)."""
    try:
        start = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime - start / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError, AttributeError):
        return None


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a flag's default, except an unset one (None: the setting decides, and the help text says so)."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


__all__ = ["EXIT_INTERRUPTED", "available_memory", "LOCK_NAME", "GuardError", "Interrupted", "OneLineParser", "RunLock",
           "atomic_torch_save", "atomic_write_bytes", "check", "check_device", "claim_folder", "cli_main", "deferred",
           "exit_interrupted", "folder_files", "handle_signals", "interrupt_message", "is_training_folder",
           "probe_writable", "remove_if_empty", "requested", "since_process_start", "DefaultsHelpFormatter"]

