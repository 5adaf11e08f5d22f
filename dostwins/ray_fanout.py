"""Episodes as Ray tasks across a cluster's nodes: ``dostwins eval --ray [ADDRESS]`` and ``dostwins collect --ray
[ADDRESS]``.

The driver (the ``dostwins`` process) keeps its part of the other paths: the episode list, the records appended to
``episodes.jsonl`` (eval) or the episodes committed to the Dexdata and ``collect_log.jsonl`` (collect), progress
and resume. Each episode is one Ray task (one CPU) that runs the one-twin path's own function,
:func:`dostwins.eval.runner.run_episode` or :func:`dostwins.collect.run_episode`, in a Ray worker process with a
twin of its own (cached per worker process, as in a process pool). What a task writes (an evaluation video, a rerun
recording, a collected episode's mp4s) goes to a scratch folder on its node and comes back to the driver as bytes
with its result: the nodes need no shared file system. At most as many tasks are in flight as the cluster has CPUs
(asked again as results come in, so nodes that join get work).

Lost workers and nodes: a task whose worker process dies, or whose node goes away, is run again by Ray (its task
retries, up to :data:`TASK_RETRIES` times, on any node). The driver receives one result per episode whatever
happened to its attempts, so every episode is recorded (or committed) once. Each attempt registers (episode, pid,
node) with an :class:`Attempts` actor on the driver's node as it starts; an episode's ``infra_retries`` is its
attempts less one (``results.json`` sums them; collect logs them and :class:`~dostwins.collect.CollectReport`
counts them). An attempt lost before it registered is not counted. An episode whose every attempt was lost is
left unscored (eval: ``infra_error`` ``worker lost: ...``, run again on resume; collect: a crash the next run
retries).

Policies: every task calls a URL's server at that URL. A served submission (a checkpoint or ``--scripted``: a
:class:`~dostwins.eval.submission.ServerProcess`) is served by :class:`ServedPolicy` actors, one per GPU of the
cluster (each holds that GPU, so its ``dexvla serve`` child sees that one alone) or, on a cluster without GPUs,
one per CPU slot (holding no CPU of its own); each runs the evaluator's ``ServerProcess`` on its node, bound to
the node's address and restarted when it dies or hangs (as ``ensure`` does on one machine), and an episode is given
the actor with the fewest episodes in flight. A timeout or crash of the policy restarts that actor's server for its
next episode, as the other paths restart theirs.

Ray is imported here alone, and this module only on the ``--ray`` path.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import uuid
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator
from urllib.parse import urlparse

if TYPE_CHECKING:
    from .collect import CollectConfig
    from .eval.runner import EvalConfig, TwinSetup
    from .eval.submission import ServerProcess
    from .eval.suites import Episode

TASK_RETRIES = 3  # Ray re-runs a task whose worker or node was lost up to this many times
ATTEMPTS_PREFIX = "dostwins-attempts-"  # the name of a run's Attempts actor starts so (in the driver's namespace)
WORKER_LOST = "worker lost"  # the infra_error kind of an evaluation episode whose every attempt was lost
log = logging.getLogger("dostwins.eval")


@contextmanager
def ray_session(address: str, num_cpus: int | None = None) -> Iterator[None]:
    """Connected to Ray for the block: to the session this process already has (a test's, a notebook's: left as
    it is), to the cluster at ``address`` (``HOST:PORT`` of its head, ``auto``, ``ray://...``), or with ``address``
    "" to a local instance started here with ``num_cpus`` CPUs (default: this machine's), shut down after."""
    try:
        import ray
    except ModuleNotFoundError:
        raise ValueError("--ray needs the ray package: pip install 'dostwins-dexvla[ray]' (or ray>=2.50)") from None

    if ray.is_initialized():
        yield
        return
    if address and num_cpus is not None:
        raise ValueError(f"ray_cpus ({num_cpus}) sets the CPUs of a local Ray instance; the cluster at {address} "
                         f"has its own")
    if address:
        ray.init(address=address, logging_level=logging.WARNING)
    else:
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, logging_level=logging.WARNING)
    try:
        yield
    finally:
        ray.shutdown()


class Attempts:
    """A Ray actor (one per run, on the driver's node): every attempt of an episode, as it starts."""

    def __init__(self) -> None:
        self.started: dict[str, list[tuple[int, str]]] = {}

    def start(self, key: str, pid: int, node: str) -> None:
        self.started.setdefault(key, []).append((pid, node))

    def of(self, key: str) -> list[tuple[int, str]]:
        """(pid, node id) of each attempt of ``key`` so far."""
        return self.started.get(key, [])

    def all(self) -> dict[str, list[tuple[int, str]]]:
        return self.started


class ServedPolicy:
    """A Ray actor serving a submission on its node: the evaluator's :class:`ServerProcess` (its args, start timeout
    and restarts), bound to the node's address; its log where the driver's would be when that folder is there (one
    machine), else not kept."""

    def __init__(self, args: list[str], start_timeout: float, max_restarts: int, log_path: str | None) -> None:
        import ray

        from .eval.submission import ServerProcess

        log = Path(log_path) if log_path and Path(log_path).parent.is_dir() else None
        self.server = ServerProcess([*args, "--host", ray.util.get_node_ip_address()], start_timeout, max_restarts,
                                    log)

    def url(self) -> str:
        """The server's URL, (re)started first if it is not answering."""
        return self.server.ensure()

    def stop(self) -> None:
        self.server.stop()


# ---------------------------------------------------------------------------------------------- worker side
def _register(attempts: Any, key: str) -> None:  # noqa: ANN401 - an actor handle
    import ray

    ray.get(attempts.start.remote(key, os.getpid(), ray.get_runtime_context().get_node_id()))


def _eval_task(ep: Episode, target: Any, setup: TwinSetup, cfg: EvalConfig, owned: bool,  # noqa: ANN401
               attempts: Any) -> tuple[dict[str, Any], dict[str, bytes]]:  # noqa: ANN401
    """One evaluation episode in this worker's twin: its record and the files it wrote (``video``, ``rrd``)."""
    import ray

    from .eval.runner import run_episode

    _register(attempts, ep.key)
    url = target if isinstance(target, str) else ray.get(target.url.remote())
    scratch = Path(tempfile.mkdtemp(prefix="dostwins-ray-"))
    try:
        rrd = scratch / "rrd" if cfg.rrd else None
        rec = run_episode(ep, url, setup, replace(cfg, rrd=None if rrd is None else str(rrd)), str(scratch), owned)
        files = {}
        if rec.get("video"):
            files["video"] = (scratch / rec["video"]).read_bytes()
        if rrd is not None and (rrd / _rrd_name(ep)).exists():
            files["rrd"] = (rrd / _rrd_name(ep)).read_bytes()
        return rec, files
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _rrd_name(ep: Episode) -> str:
    return ep.key.replace("/", "_") + ".rrd"  # as EpisodeRun names it


def _collect_task(cfg: CollectConfig, index: int, rrd: bool, attempts: Any  # noqa: ANN401
                  ) -> tuple[dict[str, Any], dict[str, bytes], bytes | None]:
    """One expert episode in this worker's twin: its result, its videos' bytes (view -> mp4) and its rerun
    recording's."""
    from .collect import run_episode

    _register(attempts, str(index))
    scratch = Path(tempfile.mkdtemp(prefix="dostwins-ray-"))
    try:
        res = run_episode(cfg, index, str(scratch), str(scratch / "rrd") if rrd else None)
        videos = {view: Path(path).read_bytes() for view, path in res.get("videos", {}).items()}
        recording = scratch / "rrd" / f"ep_{index:06d}.rrd"
        return res, videos, recording.read_bytes() if rrd and recording.exists() else None
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- driver side
def _slots() -> int:
    """Tasks to keep in flight: the cluster's CPUs now."""
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 0)))


def _attempts_actor() -> Any:  # noqa: ANN401 - an actor handle
    """This run's :class:`Attempts`, pinned to the driver's node (it outlives any other node)."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
    return ray.remote(Attempts).options(name=ATTEMPTS_PREFIX + uuid.uuid4().hex, num_cpus=0,
                                        scheduling_strategy=here).remote()


def _retries(attempts: Any, key: str) -> int:  # noqa: ANN401
    import ray

    return max(0, len(ray.get(attempts.of.remote(key))) - 1)


def _cause(e: BaseException) -> BaseException:
    """The exception a task raised, out of Ray's wrapping (nested when it came from an actor the task called)."""
    from ray.exceptions import RayTaskError

    while isinstance(e, RayTaskError) and isinstance(e.cause, BaseException) and e.cause is not e:
        e = e.cause
    return e


def _stream(items: list, submit: Callable[[Any], Any], stopped: Callable[[], bool],
            left: list) -> Iterator[tuple[Any, Any, BaseException | None, bool]]:
    """Submit ``items`` (``submit(item)`` -> an ObjectRef) while fewer than :func:`_slots` are in flight and not
    ``stopped()``; yield ``(item, value, exception, lost)`` for each as it finishes: its value, or the exception its
    task raised, or (``lost``) the Ray error of a task whose every attempt lost its worker or node. ``left`` gets the
    items not submitted; tasks still in flight when the consumer stops are cancelled."""
    import ray
    from ray.exceptions import RayError, RayTaskError

    pending: dict[Any, Any] = {}
    queue = list(items)
    try:
        while pending or (queue and not stopped()):
            room = _slots() - len(pending)
            while queue and room > 0 and not stopped():
                item = queue.pop(0)
                pending[submit(item)] = item
                room -= 1
            if not pending:
                break
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                item = pending.pop(ref)
                try:
                    value = ray.get(ref)
                except RayTaskError as e:
                    yield item, None, _cause(e), False
                except RayError as e:  # WorkerCrashedError, NodeDiedError, OutOfMemoryError, ... after the retries
                    yield item, None, e, True
                else:
                    yield item, value, None, False
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        left[:] = queue


def _lost(e: BaseException) -> str:
    why = str(e).strip().partition("\n")[0]
    return f"{WORKER_LOST}: {type(e).__name__} on each of {TASK_RETRIES + 1} attempts ({why})"


def _policy_actors(server: ServerProcess) -> list[Any]:
    """:class:`ServedPolicy` actors for ``server``'s submission: one per GPU of the cluster, else one per CPU slot."""
    import ray

    gpus = int(ray.cluster_resources().get("GPU", 0))
    n, holds = (gpus, {"num_gpus": 1, "num_cpus": 0}) if gpus else (_slots(), {"num_cpus": 0})
    actor = ray.remote(ServedPolicy).options(**holds, max_restarts=TASK_RETRIES, max_task_retries=TASK_RETRIES,
                                             scheduling_strategy="SPREAD")
    log = server.log_path
    return [actor.remote(server.args, server.start_timeout, server.max_restarts,
                         str(log.with_name(f"{log.stem}-ray{i}{log.suffix}")) if log else None) for i in range(n)]


def run_eval(todo: list[Episode], server: ServerProcess | None, url: str, setup: TwinSetup, cfg: EvalConfig,
             out: Path, finished: Callable[[dict[str, Any]], None], stopped: Callable[[], bool]) -> list[Episode]:
    """:func:`dostwins.eval.runner.evaluate`'s episodes ``todo`` as Ray tasks on ``cfg.ray`` (see the module), each
    record (``infra_retries`` set) handed to ``finished`` as it comes; none submitted once ``stopped()``. Returns the
    episodes not attempted."""
    import ray

    from .eval.results import reason_kind
    from .eval.runner import _evaluator_error, _record

    with ray_session(cfg.ray, cfg.ray_cpus):
        hosts = {n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]}
        if server is None and urlparse(url).hostname in ("127.0.0.1", "localhost", "::1") and len(hosts) > 1:
            log.warning("the policy server at %s is on this machine's loopback address: the workers on the cluster's "
                        "other machines cannot reach it (serve it on an address they can)", url)
        attempts = _attempts_actor()
        if server is not None:
            server.stop()  # the driver's own asked for the policy's info; the actors serve the episodes
        actors = _policy_actors(server) if server is not None else []
        load = [0] * len(actors)  # episodes in flight per actor
        given: dict[str, int] = {}
        task = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(_eval_task)

        def submit(ep: Episode) -> Any:  # noqa: ANN401 - an ObjectRef
            target: Any = url
            if actors:
                i = given[ep.key] = min(range(len(actors)), key=load.__getitem__)
                load[i] += 1
                target = actors[i]
            return task.remote(ep, target, setup, cfg, server is not None, attempts)

        left: list[Episode] = []
        try:
            for ep, value, error, lost in _stream(todo, submit, stopped, left):
                i = given.pop(ep.key, None)
                if i is not None:
                    load[i] -= 1
                if lost:
                    rec = _record(ep, url=url, infra_error=_lost(error))
                elif error is not None:
                    rec = _evaluator_error(ep, error)
                else:
                    rec, files = value
                    try:
                        _write_eval_files(rec, files, out, cfg, ep)
                    except OSError as e:
                        rec = _evaluator_error(ep, e)
                rec["infra_retries"] = _retries(attempts, ep.key)
                if i is not None and reason_kind(rec["failure"]) in ("timeout", "connection lost"):
                    actors[i].stop.remote()  # hung or dead: its next episode gets a fresh server
                finished(rec)
        finally:
            if actors:
                ray.wait([a.stop.remote() for a in actors], num_returns=len(actors), timeout=30)
            for a in [*actors, attempts]:
                ray.kill(a)
    return left


def _write_eval_files(rec: dict[str, Any], files: dict[str, bytes], out: Path, cfg: EvalConfig, ep: Episode) -> None:
    if "video" in files:
        path = Path(out) / rec["video"]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(files["video"])
    if "rrd" in files:
        path = Path(cfg.rrd) / _rrd_name(ep)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(files["rrd"])


def run_collect(cfg: CollectConfig, todo: list[int], work: str, rrd: str | None, address: str,
                num_cpus: int | None = None) -> Iterator[dict[str, Any]]:
    """:func:`dostwins.collect.collect`'s episodes ``todo`` as Ray tasks on the cluster at ``address`` ("": a local
    instance of ``num_cpus``), each result as :func:`dostwins.collect.run_episode`'s, its videos written under
    ``work`` for the driver to commit, with ``infra_retries``."""
    import ray

    from .collect import _crashed

    with ray_session(address, num_cpus):
        attempts = _attempts_actor()
        task = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(_collect_task)
        try:
            for index, value, error, lost in _stream(todo, lambda i: task.remote(cfg, i, rrd is not None, attempts),
                                                     lambda: False, []):
                if lost:
                    res = {"index": index, "seed": cfg.seed + index, "success": False, "steps": 0,
                           "reason": f"{_lost(error)} (it is retried on the next run)"}
                elif error is not None:
                    res = _crashed(cfg, index, error)
                else:
                    res, videos, recording = value
                    try:
                        _write_collect_files(res, videos, recording, work, rrd, index)
                    except OSError as e:
                        res = _crashed(cfg, index, e)
                res["infra_retries"] = _retries(attempts, str(index))
                yield res
        finally:
            ray.kill(attempts)


def _write_collect_files(res: dict[str, Any], videos: dict[str, bytes], recording: bytes | None, work: str,
                         rrd: str | None, index: int) -> None:
    if videos:
        folder = Path(work) / f"ep{index}"  # where run_episode writes them in a worker process of this machine
        folder.mkdir(parents=True, exist_ok=True)
        for view, data in videos.items():
            (folder / f"{view}.mp4").write_bytes(data)
        res["videos"] = {view: str(folder / f"{view}.mp4") for view in videos}
    if recording is not None and rrd is not None:
        Path(rrd).mkdir(parents=True, exist_ok=True)
        (Path(rrd) / f"ep_{index:06d}.rrd").write_bytes(recording)
