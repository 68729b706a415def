"""Worker processes of the MPC controller: each owns one `Shard` (its own solver, loaded from the compiled
cache) and answers ("reset", params, mask) and ("step", solve, x0, x_ref, u_ref) messages over a pipe.

`Worker.recv` raises RuntimeError when the worker failed, died or took longer than its timeout (s); the
controller then replaces it by an in-process shard.
"""

from __future__ import annotations

import torch

from classical.mpc.config import MPCConfig
from classical.mpc.shard import Shard

__all__ = ["Worker", "close_workers", "worker_main"]


def worker_main(conn, config: MPCConfig, dt: float, warm_start: str) -> None:  # pragma: no cover (child)
    torch.set_num_threads(1)
    try:
        shard = Shard(config, dt, warm_start=warm_start)
        conn.send(("ready", shard.solver.library_path is not None))
    except Exception as exc:  # noqa: BLE001
        conn.send(("error", repr(exc)))
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        op = msg[0]
        try:
            if op == "close":
                conn.send(("ok", None))
                return
            if op == "reset":
                shard.reset(msg[1], msg[2])
                conn.send(("ok", None))
            elif op == "step":
                conn.send(("ok", shard.step(*msg[1:])))
            else:
                conn.send(("error", f"unknown op {op!r}"))
        except Exception as exc:  # noqa: BLE001
            try:
                conn.send(("error", repr(exc)))
            except (OSError, EOFError):
                return


class Worker:
    """A child process owning one shard (its own solver, loaded from the compiled cache)."""

    def __init__(self, ctx, config: MPCConfig, dt: float, warm_start: str, timeout: float) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=worker_main, args=(child, config, dt, warm_start), daemon=True)
        self.proc.start()
        child.close()
        self.timeout = timeout
        self.alive = True

    def send(self, *msg) -> None:
        try:
            self.conn.send(msg)
        except (OSError, EOFError, ValueError):
            self.kill()

    def recv(self, timeout: float | None = None):
        """The reply to the last message; raises RuntimeError if the worker failed or died."""
        if not self.alive:
            raise RuntimeError("worker is gone")
        try:
            if not self.conn.poll(self.timeout if timeout is None else timeout):
                raise RuntimeError("worker timed out")
            status, payload = self.conn.recv()
        except (OSError, EOFError) as exc:
            self.kill()
            raise RuntimeError(f"worker died: {exc!r}") from None
        except RuntimeError:
            self.kill()
            raise
        if status == "error":
            raise RuntimeError(f"worker error: {payload}")
        return payload

    def close(self) -> None:
        """Ask the worker to exit (it answers, then returns); terminate it if it does not within 5 s."""
        if self.alive:
            try:
                self.conn.send(("close",))
                if self.conn.poll(5.0):
                    self.conn.recv()
                self.proc.join(timeout=5.0)
            except (OSError, EOFError, ValueError):
                pass
        self.kill()

    def kill(self) -> None:
        """Terminate the process now (if still running) and close the pipe."""
        self.alive = False
        try:
            if self.proc.is_alive():
                self.proc.terminate()
            self.proc.join(timeout=5.0)
        except (OSError, ValueError, AssertionError):
            pass
        try:
            self.conn.close()
        except OSError:
            pass


def close_workers(workers: list[Worker]) -> None:
    for w in workers:
        w.close()
    workers.clear()
