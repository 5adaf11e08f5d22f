"""What is evaluated: the URL of a running policy server, a checkpoint folder the evaluator serves in a process of its
own (``python -m dexvla serve``), restarting it when it dies, or the same checkpoint loaded in the evaluator's process
(:class:`~dostwins.eval.in_process.InProcessPolicy`, ``--in-process``)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from dexvla.serve.client import PolicyClient

from ..tied import spawn_tied, stop_group
from .in_process import InProcessPolicy

log = logging.getLogger("dostwins.eval")
EXIT_REFUSED = 2  # `dexvla serve`'s exit status for bad arguments or a refused checkpoint


class ServerStartError(RuntimeError):
    """The submission's policy server did not start (crashed or silent at start-up, or died too often): the
    submission cannot be evaluated, which is not a bug of the evaluator."""


class ServerProcess:
    """A ``dexvla serve`` child process on a free port; :meth:`ensure` restarts it if it has exited."""

    def __init__(self, args: list[str], start_timeout: float = 300.0, max_restarts: int = 10,
                 log_path: Path | None = None):
        self.args = list(args)
        self.start_timeout = start_timeout
        self.max_restarts = max_restarts
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None
        self.url = ""
        self.restarts = -1
        self.lock = threading.Lock()
        self.identity = " ".join(self.args)  # what an evaluation folder records as its submission

    def start(self) -> str:
        self.restarts += 1
        if self.restarts > self.max_restarts:
            raise ServerStartError(f"the policy server died {self.restarts} times; giving up")
        err = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        # tied to this process: it dies with the evaluator, even a SIGKILLed one (see dostwins.tied)
        self.proc = spawn_tied([sys.executable, "-m", "dexvla", "serve", "--port", "0", *self.args],
                               stdout=subprocess.PIPE, stderr=err, text=True, env=env)
        if self.log_path:
            err.close()
        line = _readline(self.proc, self.start_timeout)
        if not line.startswith("serving "):
            if not line:  # its stdout closed: it is exiting; let it, so that its exit status is known
                try:
                    self.proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    pass
            self.stop()
            tail = self.log_path.read_text()[-2000:] if self.log_path and self.log_path.exists() else ""
            refusal = _last_error(tail) if self.proc.poll() == EXIT_REFUSED else ""
            if refusal:  # `dexvla serve` refused its input (a bad checkpoint: say which file), it did not crash
                raise ValueError(f"the policy server refused to start ({' '.join(self.args)}): {refusal}")
            said = line.strip() or _last_error(tail) or (tail.strip().splitlines() or ["no output"])[-1]
            raise ServerStartError(f"the policy server did not start ({' '.join(self.args)}): {said} (its log: "
                                   f"{self.log_path or 'not kept'})")
        self.url = line.rsplit(" on ", 1)[1].strip()
        log.info("policy server %s at %s", "started" if self.restarts == 0 else "restarted", self.url)
        return self.url

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def ensure(self) -> str:
        """The server's URL, restarting it first if it has exited (or stopped answering)."""
        with self.lock:
            if self.alive() and PolicyClient(self.url, timeout=5).health():
                return self.url
            self.stop()
            return self.start()

    def stop(self) -> None:
        if self.proc is not None:
            stop_group(self.proc, timeout=10)

    def __enter__(self) -> ServerProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _readline(proc: subprocess.Popen, timeout: float) -> str:
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout)
    if not out:
        proc.kill()
        return f"no answer within {timeout:.0f} s"
    return out[0]


def _last_error(text: str) -> str:
    """The last ``error: ...`` line a ``dexvla serve`` wrote to its log, without the prefix ("" if none)."""
    lines = [ln for ln in text.splitlines() if ln.startswith("error: ")]
    return lines[-1][len("error: "):].strip() if lines else ""


def checkpoint_args(folder: str | Path, mean_action: bool = False, device: str = "auto") -> list[str]:
    """What ``dexvla serve`` is given for a submitted checkpoint folder (``--verify``: every file's sha256 must match
    the checkpoint's manifest.json, and a checkpoint saved without one is refused), served or loaded in process."""
    folder = Path(folder)
    if not (folder / "exp.json").exists():
        raise FileNotFoundError(f"{folder}: not a checkpoint folder (no exp.json)")
    return [str(folder), "--device", device, "--verify"] + (["--mean-action"] if mean_action else [])


def checkpoint_identity(folder: str | Path, mean_action: bool = False) -> str:
    """What an evaluation folder records as a checkpoint submission (the device, and whether it runs in process,
    are not part of it)."""
    return str(Path(folder).resolve()) + (" --mean-action" if mean_action else "")


def for_checkpoint(folder: str | Path, mean_action: bool = False, device: str = "auto",
                   log_path: Path | None = None) -> ServerProcess:
    """The server of a submitted checkpoint folder (:func:`checkpoint_args`), checked again at every restart; a
    refused checkpoint is a ValueError naming the file (the server's one-line error)."""
    proc = ServerProcess(checkpoint_args(folder, mean_action, device), log_path=log_path)
    proc.identity = checkpoint_identity(folder, mean_action)
    return proc


def in_process(args: list[str], identity: str | None = None) -> InProcessPolicy:
    """The policy of the ``dexvla serve`` arguments ``args`` (:func:`checkpoint_args`, or ``["--scripted", JSON]``)
    loaded in this process by the same code, checked the same way; ``identity``: the served one's (default the
    arguments, as :class:`ServerProcess` records them)."""
    return InProcessPolicy(args, identity if identity is not None else " ".join(args))


def wait_healthy(url: str, timeout: float, token: str = "") -> bool:
    client = PolicyClient(url, token=token, timeout=min(5.0, timeout))
    deadline = time.monotonic() + timeout
    while True:
        if client.health():
            client.close()
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.25)
