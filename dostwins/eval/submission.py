"""What is evaluated: the URL of a running policy server, a checkpoint folder the evaluator serves in a process of its
own (``python -m dexvla serve``), restarting it when it dies, the same served by several such processes
(:class:`ServerPool`: ``--servers N``, or ``--gpus N`` with child i pinned to the i-th GPU), or the same checkpoint
loaded in the evaluator's process (:class:`~dostwins.eval.in_process.InProcessPolicy`, ``--in-process``)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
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
    """A ``dexvla serve`` child process on a free port; :meth:`ensure` restarts it if it has exited. ``env``: variables
    set for the child on top of this process's (a :class:`ServerPool`'s ``CUDA_VISIBLE_DEVICES``)."""

    def __init__(self, args: list[str], start_timeout: float = 300.0, max_restarts: int = 10,
                 log_path: Path | None = None, env: dict[str, str] | None = None):
        self.args = list(args)
        self.start_timeout = start_timeout
        self.max_restarts = max_restarts
        self.log_path = log_path
        self.env = dict(env or {})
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
        env = {**os.environ, **self.env, "PYTHONUNBUFFERED": "1"}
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


class ServerPool:
    """Several :class:`ServerProcess` es of one submission on this machine, each a ``dexvla serve`` child on a port of
    its own (``dostwins eval --servers N``; ``--gpus N``: child i sees the i-th GPU alone, ``gpus[i]`` as its
    ``CUDA_VISIBLE_DEVICES``). The evaluator's twin workers share them: :meth:`pick` gives an episode the server with
    the fewest episodes in flight (so every server is kept busy while there are at least as many workers), and
    :meth:`release` takes it back when its record is in, stopping a server that hung or died so that its next
    episode restarts it (:meth:`ServerProcess.ensure`), as the one-server path does. Used from one thread (the
    evaluator's), but :meth:`ensure` starts the servers all at once."""

    def __init__(self, servers: list[ServerProcess], gpus: list[str] | None = None) -> None:
        if not servers:
            raise ValueError("a ServerPool needs at least one server")
        if gpus is not None and len(gpus) != len(servers):
            raise ValueError(f"a ServerPool of {len(servers)} servers was given {len(gpus)} GPUs")
        self.servers = list(servers)
        self.gpus: list[str | None] = list(gpus) if gpus is not None else [None] * len(servers)
        self.load = [0] * len(servers)  # episodes in flight per server
        self.identity = servers[0].identity  # what an evaluation folder records as its submission: the one server's
        self.args = servers[0].args

    def __len__(self) -> int:
        return len(self.servers)

    def ensure(self) -> str:
        """The first server's URL, every server (re)started first where it is not answering, all at once (a model
        takes a while to load); the first start error is raised once all have tried."""
        with ThreadPoolExecutor(len(self.servers), thread_name_prefix="dostwins-serve") as threads:
            started = [threads.submit(s.ensure) for s in self.servers]
        for f in started:
            f.result()  # raises the first failure
        return started[0].result()

    def pick(self) -> tuple[int, str]:
        """The server with the fewest episodes in flight (the lowest index of those) and its URL ((re)started first
        if it is not answering); one more episode is in flight there until :meth:`release`."""
        i = min(range(len(self.servers)), key=self.load.__getitem__)
        url = self.servers[i].ensure()
        self.load[i] += 1
        return i, url

    def release(self, i: int, url: str, broken: bool = False) -> None:
        """An episode :meth:`pick` gave server ``i`` (at ``url``) is over; ``broken``: the server hung or died in it,
        so it is stopped for its next episode to restart it - unless it already was (it answers at another URL)."""
        self.load[i] -= 1
        if broken and self.servers[i].url == url:
            self.servers[i].stop()

    @property
    def restarts(self) -> int:
        """Restarts of all the servers together."""
        return sum(max(0, s.restarts) for s in self.servers)

    def stop(self) -> None:
        for s in self.servers:
            s.stop()

    def __enter__(self) -> ServerPool:
        self.ensure()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_pool(args: list[str], n: int, gpus: list[str] | None = None, identity: str | None = None,
               log_dir: Path | None = None) -> ServerPool:
    """A :class:`ServerPool` of ``n`` servers of the ``dexvla serve`` arguments ``args`` (:func:`checkpoint_args`, or
    ``["--scripted", JSON]``), not started; with ``gpus`` (``n`` ``CUDA_VISIBLE_DEVICES`` ids, :func:`gpu_ids`)
    server i sees ``gpus[i]`` alone. ``identity``: the submission as the evaluation records it (default: as one
    :class:`ServerProcess` of ``args`` records it); logs ``log_dir/server-<i>.log``."""
    if n < 1:
        raise ValueError(f"a pool of {n} policy servers: at least 1")
    servers = []
    for i in range(n):
        s = ServerProcess(args, log_path=log_dir / f"server-{i}.log" if log_dir else None,
                          env={"CUDA_VISIBLE_DEVICES": gpus[i]} if gpus else None)
        if identity is not None:
            s.identity = identity
        servers.append(s)
    return ServerPool(servers, gpus)


def gpu_ids(n: int) -> list[str]:
    """The ``CUDA_VISIBLE_DEVICES`` ids of the first ``n`` GPUs this process sees (its own ``CUDA_VISIBLE_DEVICES``
    entries in order, else 0..n-1); a ValueError saying how many there are when fewer than ``n`` (counted by
    ``torch.cuda.device_count()``, imported here only)."""
    import torch

    count = torch.cuda.device_count()
    said = os.environ.get("CUDA_VISIBLE_DEVICES")
    if said is None:
        ids = [str(i) for i in range(count)]
    else:
        ids = [d.strip() for d in said.split(",") if d.strip()][:count]
    if n > len(ids):
        seen = f" (CUDA_VISIBLE_DEVICES={said})" if said is not None else ""
        raise ValueError(f"this machine has {len(ids)} GPU{'s' if len(ids) != 1 else ''}{seen}, not {n} "
                         f"(torch.cuda.device_count())")
    return ids[:n]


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


def checkpoint_args(folder: str | Path, mean_action: bool = False, device: str = "auto",
                    dataset: str = "") -> list[str]:
    """What ``dexvla serve`` is given for a submitted checkpoint folder (``--verify``: every file's sha256 must match
    the checkpoint's manifest.json, and a checkpoint saved without one is refused), served or loaded in process;
    ``dataset``: which of a checkpoint trained on several datasets is served (its name or robot; default the first)."""
    folder = Path(folder)
    if not (folder / "exp.json").exists():
        raise FileNotFoundError(f"{folder}: not a checkpoint folder (no exp.json)")
    return ([str(folder), "--device", device, "--verify"] + (["--mean-action"] if mean_action else [])
            + (["--dataset", dataset] if dataset else []))


def checkpoint_identity(folder: str | Path, mean_action: bool = False, dataset: str = "") -> str:
    """What an evaluation folder records as a checkpoint submission (the device, and whether it runs in process,
    are not part of it; the dataset served is)."""
    return str(Path(folder).resolve()) + (" --mean-action" if mean_action else "") + (
        f" --dataset {dataset}" if dataset else "")


def for_checkpoint(folder: str | Path, mean_action: bool = False, device: str = "auto",
                   log_path: Path | None = None, dataset: str = "") -> ServerProcess:
    """The server of a submitted checkpoint folder (:func:`checkpoint_args`), checked again at every restart; a
    refused checkpoint is a ValueError naming the file (the server's one-line error)."""
    proc = ServerProcess(checkpoint_args(folder, mean_action, device, dataset), log_path=log_path)
    proc.identity = checkpoint_identity(folder, mean_action, dataset)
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
