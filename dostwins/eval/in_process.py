"""A submission run in the evaluator's process (``dostwins eval CHECKPOINT --in-process``): the policy is loaded here
as ``dexvla serve`` loads it, and each step of a batch of twins asks it once for the chunks of every world that needs
one, as one batch (``act_batch``, the forward pass the server's dynamic batching runs).

    policy = in_process(checkpoint_args(folder, device="cuda"), checkpoint_identity(folder))
    info = policy.info()                         # loads it (verified against its manifest first)
    client = policy.client(session, "sync")      # a DexClient per episode, its requests answered by the batch
    ...                                          # each world's client.act(obs): an action, or NeedChunk
    policy.answer()                              # one batch for every request made since the last answer

Every world keeps its own :class:`~dexvla.serve.client.DexClient` (the execution schemes, their chunk bookkeeping,
delta integration: the served path's code). Its requests go to :class:`_WorldClient`, which either returns the answer
the last batch computed for it or records the observation and raises :class:`NeedChunk` before the scheme changed
anything; the evaluator then runs one batch (:meth:`InProcessPolicy.answer`) and asks those worlds again. Requests a
scheme sends in the background (async_blend, rtc) join the batch of the step they leave in, and their chunk is there
when the scheme takes it over. A stateful policy (MemoryVLA) answers one request at a time, its episode state swapped
per session by the server's own :class:`~dexvla.serve.server.InferenceQueue`.

The one module besides the training callback that runs dexvla's model stack in this process (the import rule's
exception, tests/dexvla/test_layers.py): it is imported only for ``--in-process`` evaluations.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

from dexvla.policies.types import ActionChunk, Observation, PolicyInfo
from dexvla.serve.client import DexClient, PolicyClient, ServerError
from dexvla_client.wire import check_actions


class NeedChunk(Exception):  # noqa: N818 - a signal, not an error
    """A world's client asked for a chunk the batch has not computed yet (raised before its scheme changed)."""


@dataclass
class _Request:
    client: _WorldClient
    obs: Observation
    reset: bool
    then: Callable[[], None] | None = None  # a background request: resolve its future once answered
    answer: tuple[ActionChunk, dict[str, float]] | Exception | None = field(default=None)


class InProcessPolicy:
    """The policy ``dexvla serve ARGS`` would serve (``args``: :func:`~dostwins.eval.submission.checkpoint_args`, or
    ``["--scripted", JSON]``), loaded here on first use by the same code (``dexvla.serve.cli.load_servable``; a
    checkpoint is read with ``--verify``: every file's sha256 against its manifest). ``identity`` is what
    ``eval.json`` records as the submission (the served one's: a resumed evaluation may switch between the two)."""

    def __init__(self, args: list[str], identity: str):
        self.args = list(args)
        self.identity = identity
        self.policy: Any = None  # a dexvla Servable
        self._info: PolicyInfo | None = None
        self._queue: Any = None  # the server's InferenceQueue, for a stateful policy
        self._worker: ThreadPoolExecutor | None = None  # the one thread that runs the policy (as a server's does)
        self.pending: list[_Request] = []
        self.batches = 0

    def load(self) -> None:
        if self.policy is not None:
            return
        from dexvla.serve.cli import add_parser, load_servable

        parser = argparse.ArgumentParser(prog="dostwins eval --in-process")
        add_parser(parser.add_subparsers())
        self.policy = load_servable(parser.parse_args(["serve", *self.args]))
        self._info = self.policy.info()

    def info(self) -> PolicyInfo:
        self.load()
        return self._info

    def client(self, session: str, scheme: str, replan: int | None = None) -> DexClient:
        """One episode's client (``session`` names its episode state for a stateful policy)."""
        self.load()
        return _BatchedDexClient(_WorldClient(self, session), scheme, replan=replan)

    def answer(self) -> float:
        """Run the requests made since the last answer as one batch (a stateful policy: one at a time); each
        request's client then returns its chunk (a background request's future is resolved). Returns the seconds
        it took (0 with nothing to answer)."""
        todo, self.pending = self.pending, []
        if not todo:
            return 0.0
        t0 = time.perf_counter()
        try:
            chunks = self._chunks(todo)
        except Exception as e:  # noqa: BLE001 - the policy failed: each request of the batch fails with it
            err = ServerError(500, f"policy failed: {type(e).__name__}: {e}")  # what the server answers
            for r in todo:
                r.answer = err
        else:
            dt = 1000 * (time.perf_counter() - t0)
            for r, c in zip(todo, chunks, strict=True):
                try:  # checked as the served path's client checks an answer
                    actions = check_actions(c.actions, action_dim=self._info.action_dim)
                    r.answer = (ActionChunk(actions, c.meaning, list(c.gripper_dims)),
                                {"queue_ms": 0.0, "model_ms": dt, "batch": len(todo)})
                except ValueError as e:
                    r.answer = e
        self.batches += 1
        for r in todo:
            r.client.answers.append(r)
            if r.then is not None:
                r.then()
        return time.perf_counter() - t0

    def _chunks(self, todo: list[_Request]) -> list[ActionChunk]:
        """The policy's chunks for ``todo``, computed on a thread of its own, as a server's worker runs it (measured
        on a 2-core CPU: a batch of the tiny checkpoint took 0.2-1.5 s on the evaluator's main thread, 50-115 ms
        there)."""
        if getattr(self.policy, "stateful", False):  # per session, one at a time, as the server runs it
            if self._queue is None:
                from dexvla.serve.server import InferenceQueue

                self._queue = InferenceQueue(self.policy, max_batch=1)
            return [self._queue.submit(r.obs, r.reset, r.client.session)[0] for r in todo]
        if self._worker is None:
            self._worker = ThreadPoolExecutor(1, thread_name_prefix="dexvla-in-process")
        chunks = self._worker.submit(self.policy.act_batch, [r.obs for r in todo]).result()
        if len(chunks) != len(todo):
            raise RuntimeError(f"the policy answered {len(chunks)} chunks for {len(todo)} observations")
        return chunks

    def stop(self) -> None:
        """Done with it (as a :class:`~dostwins.eval.submission.ServerProcess` is stopped): the thread that runs it
        ends (a later batch starts another); the policy stays loaded."""
        if self._queue is not None:
            self._queue.close()
            self._queue = None
        if self._worker is not None:
            self._worker.shutdown()
            self._worker = None


class _WorldClient(PolicyClient):
    """One world's connection to the in-process policy: ``act`` returns the answer the last batch computed for its
    request, or records the request and raises :class:`NeedChunk`."""

    def __init__(self, policy: InProcessPolicy, session: str):  # no HTTP connection: PolicyClient's fields only
        super().__init__("http://in-process", session=session)
        self.owner = policy
        self.answers: list[_Request] = []

    def info(self, refresh: bool = False) -> PolicyInfo:
        return self.owner.info()

    def health(self) -> bool:
        return True

    def act(self, obs: Observation, reset: bool = False) -> tuple[ActionChunk, dict[str, float]]:
        if self.answers:
            answer = self.answers.pop(0).answer
            if isinstance(answer, Exception):
                raise answer
            return answer
        self.owner.pending.append(_Request(self, obs, reset))
        raise NeedChunk

    def later(self, obs: Observation, then: Callable[[], None]) -> None:
        """A background request: in the next batch; ``then`` runs once it is answered."""
        self.owner.pending.append(_Request(self, obs, False, then))

    def close(self) -> None:
        self.answers.clear()


class _BatchedDexClient(DexClient):
    """A :class:`DexClient` whose background requests (async_blend, rtc) join the next batch instead of leaving on a
    thread of their own: the chunk is computed with the step's other requests and waiting when the scheme takes it
    over (``delay`` steps later)."""

    def _in_background(self, obs: Observation) -> Future:
        fut: Future = Future()

        def answered() -> None:
            try:
                fut.set_result(self._request(obs))  # the answer, made absolute as any request's
            except Exception as e:  # noqa: BLE001 - handed to whoever takes the chunk over
                fut.set_exception(e)

        self.client.later(obs, answered)
        return fut
