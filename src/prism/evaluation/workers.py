"""Environments in subprocesses, one per worker, driven step by step from the main process.

A worker that crashes (the process dies, or the env raises) is reported to the caller as an
:class:`EnvCrash` and can be restarted; the rollout runner retries the trial instead of
killing the whole evaluation. Workers are fresh interpreters (``python -m
prism.evaluation.workers``) talking over a socket pair: no torch/thread state is forked, and
unlike multiprocessing's spawn the caller needs no ``if __name__ == "__main__"`` guard (scripts,
notebooks and stdin all work). A worker's stderr goes to a log file whose tail a crash report
quotes.
"""

from __future__ import annotations

import os
import pickle
import socket
import subprocess
import sys
import tempfile
import traceback
from multiprocessing.connection import Connection
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class EnvCrash(RuntimeError):
    """An environment worker died or raised; the message says which and why."""


@dataclass
class EnvSpec:
    """What a worker builds: ``gymnasium.make(env_id, **kwargs)`` after importing ``modules``."""

    env_id: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    modules: tuple[str, ...] = ("remembench",)
    # if set, the worker also runs ``remembench.make_expert(env, **expert)`` and answers
    # "expert_step" by stepping the env with the expert's action (validates the evaluator)
    expert: dict[str, Any] | None = None


def _worker(conn, spec: EnvSpec) -> None:
    env = None
    try:
        import importlib

        import gymnasium as gym

        for m in spec.modules:
            importlib.import_module(m)
        env = gym.make(spec.env_id, **spec.kwargs)
        expert, last = None, None
        conn.send(("ok", None))
        while True:
            cmd, arg = conn.recv()
            if cmd == "reset":
                last = env.reset(seed=arg)
                if spec.expert is not None:
                    import remembench

                    expert = remembench.make_expert(env, **spec.expert)
                    expert.reset(*last)
                conn.send(("ok", last))
            elif cmd == "step":
                conn.send(("ok", env.step(arg)))
            elif cmd == "expert_step":
                action = expert.act(*last)
                out = env.step(action)
                last = (out[0], out[4])
                conn.send(("ok", out))
            elif cmd == "crash":  # used by tests: die like a segfaulting simulator would
                os._exit(1)
            elif cmd == "close":
                break
            else:
                conn.send(("error", f"unknown command {cmd!r}"))
    except (EOFError, KeyboardInterrupt):
        pass
    except Exception:
        try:
            conn.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass
    finally:
        if env is not None:
            try:
                env.close()
            except Exception:
                pass


class EnvWorker:
    """One environment in its own process."""

    def __init__(self, spec: EnvSpec, start_timeout: float = 300.0):
        self.spec = spec
        parent, child = socket.socketpair()
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        env.setdefault("MUJOCO_GL", "egl")
        env["PYTHONPATH"] = os.pathsep.join([p for p in sys.path if p] + [env.get("PYTHONPATH", "")])
        self._log = tempfile.NamedTemporaryFile(prefix="prism-env-worker-", suffix=".log", delete=False)
        self._proc = subprocess.Popen([sys.executable, "-m", "prism.evaluation.workers", str(child.fileno())],
                                      pass_fds=(child.fileno(),), env=env, stdin=subprocess.DEVNULL,
                                      stdout=self._log, stderr=self._log)
        child.close()
        self._conn = Connection(parent.detach())
        self._conn.send(pickle.dumps(spec))
        self._pending = "start"
        self._call_result(start_timeout, "start")

    def _log_tail(self, chars: int = 1500) -> str:
        try:
            with open(self._log.name, errors="replace") as f:
                text = f.read()
        except OSError:
            return ""
        lines = [l for l in text.splitlines() if "[robosuite" not in l]  # robosuite's start-up chatter
        tail = "\n".join(lines)[-chars:]
        return f"\n--- worker log ({self._log.name}) ---\n{tail}" if tail else ""

    def _call_result(self, timeout: float, what: str):
        try:
            if not self._conn.poll(timeout):
                raise EnvCrash(f"env worker for {self.spec.env_id} did not answer '{what}' within {timeout:.0f} s")
            status, payload = self._conn.recv()
        except (EOFError, BrokenPipeError, ConnectionResetError, OSError) as e:
            code = self._proc.poll()
            raise EnvCrash(f"env worker for {self.spec.env_id} died during '{what}' "
                           f"(exit code {code}): {e!r}{self._log_tail()}") from None
        if status != "ok":
            raise EnvCrash(f"env {self.spec.env_id} raised during '{what}':\n{payload}")
        return payload

    def send(self, cmd: str, arg: Any = None) -> None:
        """Start a command; collect its answer with :meth:`recv` (lets many workers run at once)."""
        self._pending = cmd
        try:
            self._conn.send((cmd, arg))
        except (BrokenPipeError, OSError) as e:
            raise EnvCrash(f"env worker for {self.spec.env_id} is gone (exit code {self._proc.poll()}): "
                           f"{e!r}{self._log_tail()}") from None

    def recv(self, timeout: float = 120.0):
        return self._call_result(timeout, self._pending)

    def call(self, cmd: str, arg: Any = None, timeout: float = 120.0):
        self.send(cmd, arg)
        return self.recv(timeout)

    def reset(self, seed: int):
        return self.call("reset", int(seed))

    def step(self, action: np.ndarray):
        return self.call("step", np.asarray(action, dtype=np.float32))

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    def close(self) -> None:
        try:
            if self.alive:
                self._conn.send(("close", None))
                self._proc.wait(timeout=10)
        except (BrokenPipeError, OSError, subprocess.TimeoutExpired):
            pass
        if self.alive:
            self._proc.kill()
            self._proc.wait(timeout=5)
        self._conn.close()
        self._log.close()
        try:
            os.unlink(self._log.name)
        except OSError:
            pass


def _main(fd: int) -> None:
    conn = Connection(fd)
    spec = pickle.loads(conn.recv())
    _worker(conn, spec)


if __name__ == "__main__":
    _main(int(sys.argv[1]))
