"""Child processes that do not outlive the process that started them, however it ends (a SIGKILL runs no
``finally``): :func:`spawn_tied` for a command (the evaluator's policy server), :func:`exit_with_parent` for the
workers of a process pool (collection's and evaluation's twin workers).

:func:`spawn_tied` starts a command

- in a process group of its own: a Ctrl-C at the terminal reaches the evaluator alone, which then stops the
  child itself (:func:`stop_group` signals the whole group, so whatever the child started goes with it);
- on Linux, with ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills the child when its parent dies.

Why it is done this way:

- The prctl is made by a small Python launcher that then ``exec``s the command (the setting survives
  ``execve``), not in a ``preexec_fn``: code run between fork and exec in a multithreaded parent can
  deadlock on a lock another thread held at the fork, while the launcher runs single-threaded after exec.
  The parent may die between the fork and the prctl: the launcher then sees another parent pid and exits.
- The kernel sends the parent-death signal when the *thread* that forked exits, not the process: a child
  forked from a short-lived thread would be killed when that thread ends. So every fork happens on one
  daemon thread that lives as long as the process (whatever thread asks), and the child dies exactly when
  the evaluator process does.

Elsewhere than Linux only the process group is set up (a killed evaluator there can leave its child running).
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import Future
from typing import Any

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>

_LAUNCHER = f"""\
import ctypes, os, signal, sys
if ctypes.CDLL(None, use_errno=True).prctl({PR_SET_PDEATHSIG}, int(signal.SIGKILL), 0, 0, 0) != 0:
    sys.exit("prctl(PR_SET_PDEATHSIG) failed: " + os.strerror(ctypes.get_errno()))
if os.getppid() != int(sys.argv[1]):
    sys.exit(1)  # the parent died before the prctl: nobody is left to serve
os.execvp(sys.argv[2], sys.argv[2:])
"""


class _Spawner:
    """One daemon thread that forks every tied child (see the module's notes on PR_SET_PDEATHSIG)."""

    def __init__(self) -> None:
        self.jobs: queue.SimpleQueue = queue.SimpleQueue()
        self.thread: threading.Thread | None = None
        self.lock = threading.Lock()

    def popen(self, cmd: list[str], kwargs: dict[str, Any]) -> subprocess.Popen:
        with self.lock:
            if self.thread is None or not self.thread.is_alive():  # first use, or in a forked process
                self.thread = threading.Thread(target=self._run, name="dostwins-spawner", daemon=True)
                self.thread.start()
        done: Future = Future()
        self.jobs.put((done, cmd, kwargs))
        return done.result()

    def _run(self) -> None:
        while True:
            done, cmd, kwargs = self.jobs.get()
            try:
                done.set_result(subprocess.Popen(cmd, **kwargs))
            except BaseException as e:  # noqa: BLE001 - handed to the caller; the spawner thread lives on
                done.set_exception(e)


_SPAWNER = _Spawner()


def spawn_tied(cmd: list[str], **popen_kwargs: Any) -> subprocess.Popen:
    """``subprocess.Popen(cmd, **popen_kwargs)`` in a new process group, killed when this process dies."""
    popen_kwargs["process_group"] = 0
    if sys.platform.startswith("linux"):
        cmd = [sys.executable, "-c", _LAUNCHER, str(os.getpid()), *cmd]
    return _SPAWNER.popen(cmd, popen_kwargs)


def stop_group(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGTERM to the child's process group, SIGKILL if the child has not exited after ``timeout`` seconds;
    the child is reaped."""
    if proc.poll() is not None:
        return
    _signal_group(proc, signal.SIGTERM)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        _signal_group(proc, signal.SIGKILL)
        proc.wait()


def _signal_group(proc: subprocess.Popen, sig: signal.Signals) -> None:
    try:
        os.killpg(proc.pid, sig)  # the child leads its group (process_group=0)
    except ProcessLookupError:  # no such group: the child alone (a no-op once it has exited)
        proc.send_signal(sig)


PARENT_POLL_S = 0.25  # how often a pool worker checks that the process that started it is alive


def exit_with_parent(parent: int, poll_s: float = PARENT_POLL_S) -> None:
    """Pool initializer: end this worker process as soon as ``parent`` (the pid of the process that started
    it) is no longer its parent, i.e. the parent died, even by SIGKILL, and the worker was re-parented.

    A spawned worker never sees its queues close (it holds both ends of their pipes), so without this it
    outlives a killed parent, blocked on a queue, for good. The check runs in a daemon thread; it holds
    nothing, so the pool's own shutdown is unchanged. (``PR_SET_PDEATHSIG`` would fire when the *thread*
    that started the worker exits, which a pool does not control.)"""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)  # the scratch files of an episode in progress are removed by the next run

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
