"""Run a suite's episodes against a policy server, in worker processes, recording each episode as it ends.

Each episode: wait until the server answers (up to ``connect_timeout``), reset the twin with the episode's
seed, then step it with the actions a :class:`~dexvla.serve.client.DexClient` makes of the server's chunks
until the task succeeds or its horizon runs out. Every episode that does not succeed has a reason (the
record's ``failure``), and none ends the evaluation: ``horizon reached`` (the steps ran out; with the
progress reached), ``timeout`` (no answer within ``step_timeout``), ``connection lost`` (a server the
evaluator runs died mid-episode: it is restarted for the next one), ``server error`` (a 5xx/4xx answer),
``malformed actions`` (wrong shape, NaN).

What is not the policy's doing leaves its episode unscored (the record's ``infra_error``; not counted in
the success rate, run again on resume): ``unreachable`` (no server at the episode's start within
``connect_timeout``), ``connection lost`` when the submission is a URL (a server someone else runs went
away mid-episode), ``evaluator error``. Once a URL's server is unreachable the evaluation stops: the
episodes left are recorded ``not attempted`` rather than each waiting ``connect_timeout`` for it.

The twin's controller comes from the server's ``/v1/info``: the controller the actions were recorded for
(:data:`~dostwins.robots.controllers.DEFAULT_CONTROLLER` when it names none); chunks whose meaning is
``delta`` or ``relative`` are integrated into absolute targets by the client, so those run on the
controller's ``absolute_form`` (``ee_delta`` -> ``ee_abs``). Its views are the policy's cameras, at the size
they were recorded (``camera_sizes``).

An :class:`~dostwins.eval.in_process.InProcessPolicy` (``--in-process``) is the same checkpoint loaded in this process:
its episodes run as the worlds of batches of twins, and each step asks it once for the chunks of every world that
needs one (:func:`_ask_in_process`), with the same records (``url`` ``in-process``), videos and resume.

A :class:`~dostwins.eval.submission.ServerPool` (``--servers N``, ``--gpus N``) is the submission served by several
``dexvla serve`` children: the twin workers' episodes go to the server with the fewest in flight, a server that hung or
died is restarted for its next episode, and each record notes its ``server`` (index) and ``gpu`` (its
``CUDA_VISIBLE_DEVICES``, None off a GPU); records, videos, results and resume are the one server's.

Resuming an evaluation whose episodes are all recorded starts no server: the results are summarized from
the records and the policy ``eval.json`` recorded. Off a terminal progress is a plain line every ~10 s
(:class:`dexvla.progress.Progress`).
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dexvla.data.imagesize import ImageSize
from dexvla.policies.types import PolicyInfo
from dexvla.serve.client import SCHEMES, DexClient, PolicyClient, ServerError

from dexvla.progress import Progress
from ..external import is_external
from ..robots.controllers import DEFAULT_CONTROLLER, controller_class
from ..tied import exit_with_parent
from .results import append_record, horizon_reason, read_records, reason_kind, summarize, write_results
from .in_process import InProcessPolicy, NeedChunk
from .submission import ServerPool, ServerProcess, wait_healthy
from .suites import Episode, get_suite

log = logging.getLogger("dostwins.eval")
META_FILE = "eval.json"
IN_PROCESS = "in-process"  # the records' url of an in-process policy's episodes
BROKEN = ("timeout", "connection lost")  # failure kinds after which an owned server is restarted


@dataclass
class EvalConfig:
    suite: str = "demo"
    episodes: int | None = None  # per suite entry (default: the suite's)
    seed: int | None = None  # first episode seed (default: the suite's)
    workers: int = 1
    scheme: str = "sync"  # DexClient execution scheme
    replan: int | None = None  # sync: actions executed per chunk (default: the whole chunk)
    step_timeout: float = 30.0  # seconds one chunk may take
    connect_timeout: float = 30.0  # seconds to wait for an unreachable server before an episode
    video: bool = True
    max_steps: int | None = None  # cap every episode (default: the task's horizon); for quick checks
    controller: str = ""  # override the controller the server's info names (one of dostwins.robots.controllers)
    token: str = ""
    render_mode: str | None = None  # mesh | splat | hybrid for every camera; None: each camera's own (the scene's)
    rrd: str | None = None  # a folder for a rerun recording of every episode, <episode>.rrd (dostwins.rrd)
    backend: str = "mujoco"  # physics: mujoco (MuJoCo C) | mjwarp (dostwins.sim: `worlds` twins in one batch)
    worlds: int = 1  # episodes stepped together per batch (> 1, or backend mjwarp: the batched path)
    sim_device: str | None = None  # the mjwarp backend's Warp device (default cuda when present, else cpu)
    cameras_on_device: bool = False  # mjwarp: every world's views rendered on the device (DeviceCameras); an
    # in-process policy reads them there (no host copy but a video's frames), a served one gets host copies
    ray: str | None = None  # episodes as Ray tasks (dostwins.ray_fanout): "" a local Ray instance, else its address
    ray_cpus: int | None = None  # the local Ray instance's CPUs, i.e. episodes at a time (default: this machine's)

    def __post_init__(self) -> None:
        from ..sim.options import check_backend

        check_backend(self.backend, self.worlds, "EvalConfig")
        if self.cameras_on_device and self.backend != "mjwarp":
            raise ValueError(f"EvalConfig.cameras_on_device renders the mjwarp backend's worlds, not "
                             f"{self.backend!r}'s")
        if self.ray is not None and (self.workers > 1 or self.worlds > 1 or self.backend != "mujoco"):
            raise ValueError(f"EvalConfig.ray with workers {self.workers}, worlds {self.worlds} on {self.backend}: "
                             f"on Ray every episode is a task with a twin of its own; use ray, workers or worlds")
        if self.ray_cpus is not None and (self.ray != "" or self.ray_cpus < 1):
            raise ValueError(f"EvalConfig.ray_cpus ({self.ray_cpus}) is the CPUs (>= 1) of a local Ray instance "
                             f"(ray \"\"), not of {'a cluster' if self.ray else 'no Ray'}")
        if self.workers > 1 and (self.backend != "mujoco" or self.worlds > 1):
            raise ValueError(f"EvalConfig.workers is {self.workers} with worlds {self.worlds} on {self.backend}: a "
                             f"batch of twins runs in one process; use workers or worlds, not both")
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {self.scheme!r}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.controller:
            controller_class(self.controller)


@dataclass
class TwinSetup:
    """What every episode's twin is built with (the same for a whole evaluation)."""

    controller: str
    views: tuple[str, ...]
    size: ImageSize | None  # every view's, as the policy's data was recorded (None: the scene's camera sizes)
    render_mode: str | None = None  # every camera's render mode (None: the scene's per camera)

    def to_json(self) -> dict[str, Any]:
        """As ``eval.json`` records it (``size`` as ``[width, height]``, the order it has always had there)."""
        return {"controller": self.controller, "views": list(self.views),
                "size": self.size.to_wh() if self.size else None, "render_mode": self.render_mode}


def twin_setup(info: PolicyInfo, controller: str = "", render_mode: str | None = None) -> TwinSetup:
    """The twin a policy's ``/v1/info`` asks for: its controller (``controller`` overrides it; the absolute form
    of it for delta and relative chunks, which the client integrates; command chunks go to the controller as
    they are), its cameras as views, at their recorded ``[height, width]``."""
    c = controller or info.controller or DEFAULT_CONTROLLER
    if info.meaning in ("delta", "relative"):
        c = controller_class(c).absolute_form
    sizes = [info.camera_sizes[v] for v in info.cameras if v in info.camera_sizes]
    size = ImageSize(height=int(sizes[0][0]), width=int(sizes[0][1])) if sizes else None
    return TwinSetup(c, tuple(info.cameras), size, render_mode)


# ---------------------------------------------------------------------------------------------- one episode
def _env(ep: Episode, setup: TwinSetup):  # noqa: ANN202
    if is_external(ep.task):  # another project's benchmark, in its own process (dostwins.external)
        from ..external.sideenv import cached_side_env

        return cached_side_env(ep.task, setup.views, setup.size)
    from ..env import cached_env

    return cached_env(ep.task, robot=ep.robot, controller=setup.controller, views=setup.views,
                      image_size=setup.size, scene=ep.scene or None, render_mode=setup.render_mode)


class EpisodeRun:
    """One episode against a policy server in a twin (a lone env, or a world of a batch), always ending in its
    record: the policy's failures become its ``failure``, a server that cannot be reached its ``infra_error``
    (so does one that goes away mid-episode unless ``owned``: the evaluator runs that server, so its death is the
    submission's crash). :func:`run_episode` and the batched path drive it the same way: :meth:`reachable`,
    :meth:`start`, then :meth:`act` (:meth:`observe` then :meth:`ask`) and :meth:`stepped` until either says the
    episode is over, :meth:`finish`. With ``policy`` (an :class:`InProcessPolicy`) the client is that policy's in
    this process instead of a server's."""

    def __init__(self, ep: Episode, url: str, setup: TwinSetup, cfg: EvalConfig, out: str, owned: bool = False,
                 policy: InProcessPolicy | None = None):
        self.ep, self.url, self.setup, self.cfg, self.out = ep, url, setup, cfg, out
        self.policy = policy
        self.rec = _record(ep, url=url)
        self.t_start = time.perf_counter()
        self.lost = "failure" if owned else "infra_error"
        self.limit = ""
        self.client: DexClient | None = None
        self.recording = None  # the rerun recording, when asked for
        self.frames: list[np.ndarray] = []
        self.policy_s = self.env_s = 0.0
        self.step = 0
        self.steps = 0
        self.env = None
        self.obs: dict[str, Any] = {}

    def reachable(self) -> bool:
        """Whether the server answers within ``connect_timeout``; if not, the record is final (``infra_error``)."""
        if self.policy is not None or wait_healthy(self.url, self.cfg.connect_timeout, self.cfg.token):
            return True
        self.rec.update(infra_error=f"unreachable: no policy server answered at {self.url} within "
                                    f"{self.cfg.connect_timeout:g} s", wall_s=time.perf_counter() - self.t_start)
        return False

    def connect(self) -> bool:
        """The client of this episode's session; False (the record says why) when the server's info is unreadable."""
        cfg = self.cfg
        if self.policy is not None:
            self.client = self.policy.client(f"{self.ep.key}-{time.time_ns()}", cfg.scheme, cfg.replan)
            return True
        try:
            self.client = DexClient(PolicyClient(self.url, cfg.token, cfg.step_timeout,
                                                 session=f"{self.ep.key}-{time.time_ns()}"), cfg.scheme,
                                    replan=cfg.replan)
            return True
        except (ServerError, OSError, ValueError) as e:
            self.rec[self.lost] = f"connection lost: {type(e).__name__}: {e} before the first step"
            return False

    def start(self, env: Any, obs: dict[str, Any]) -> None:  # noqa: ANN401 - a TwinEnv
        """The twin, reset with the episode's seed, and its first observation. Another project's benchmark
        (:class:`~dostwins.external.sideenv.SideEnv`) calls the policy server from its own process, through the
        light client: its client replaces this process's."""
        self.env, self.obs = env, obs
        if hasattr(env, "policy_client"):
            cfg = self.cfg
            self.client.close()
            self.client = env.policy_client(self.url, cfg.token, cfg.step_timeout, cfg.scheme, cfg.replan,
                                            f"{self.ep.key}-{time.time_ns()}")
        self.action_dim = len(env.controller.action_names())
        if self.cfg.rrd:
            from ..rrd import TwinEpisodeRecording

            self.recording = TwinEpisodeRecording(Path(self.cfg.rrd) / (self.ep.key.replace("/", "_") + ".rrd"), env,
                                                  f"eval {self.ep.key}")
        self.steps = min(env.task.horizon, self.cfg.max_steps or env.task.horizon)
        self.limit = f"max_steps {self.steps}" if self.steps < env.task.horizon else f"the task's horizon, {self.steps}"

    def act(self) -> np.ndarray | None:
        """The policy's action for the current observation; None when the episode is over (the record says why)."""
        return self.ask() if self.observe() else None

    def observe(self) -> bool:
        """Whether the episode goes on; if so, the current observation's frame is recorded (once per step)."""
        if self.step >= self.steps:
            return False
        if self.cfg.video:
            self.frames.append(_host_frame(self.obs["images"][self.setup.views[0]]))
        return True

    def ask(self) -> np.ndarray | None:
        """The client's action for the current observation (:meth:`observe` first); None when the policy failed
        (the record says why). An in-process policy's client may raise :class:`NeedChunk` (nothing changed: ask
        again once the policy has answered the batch)."""
        step, cfg = self.step, self.cfg
        t0 = time.perf_counter()
        try:
            action = self.client.act(self.obs)
        except TimeoutError:
            return self._fail(f"timeout: no chunk within {cfg.step_timeout:g} s at step {step}")
        except ServerError as e:
            return self._fail(f"server error: {e} at step {step}")
        except ValueError as e:
            return self._fail(f"malformed actions: {e} at step {step}")
        except OSError as e:
            return self._fail(f"connection lost: {type(e).__name__}: {e} at step {step}", self.lost)
        self.policy_s += time.perf_counter() - t0
        if action.shape != (self.action_dim,):
            return self._fail(f"malformed actions: {action.shape[0]} dims, the twin's {self.setup.controller} "
                              f"controller takes {self.action_dim} at step {step}")
        if self.recording is not None:
            self.recording.step(step, self.obs, action)
        return action

    def _fail(self, reason: str, field: str = "failure") -> None:
        self.rec[field] = reason
        self.steps = self.step  # over

    def stepped(self, result: tuple[dict[str, Any], float, bool, bool, dict[str, Any]], env_s: float) -> bool:
        """Take what the twin's step returned (``env_s`` seconds); True when the episode is over."""
        self.obs, _r, done, truncated, info = result
        self.env_s += env_s
        self.step += 1
        self.rec.update(steps=self.step, success=bool(info["success"]),
                        progress={k: float(v) for k, v in info["progress"].items()})
        if done or truncated:
            self.steps = self.step
        return self.step >= self.steps

    def close(self) -> None:
        """Let go of the server session (at the end, or when the episode is given up)."""
        if self.client is not None:
            self.client.close()
            self.client = None

    def finish(self) -> dict[str, Any]:
        rec = self.rec
        self.close()
        if self.recording is not None:
            if rec["steps"]:
                self.recording.step(rec["steps"], self.obs)  # the state the last action led to
            self.recording.close()
        if self.limit and not rec["success"] and rec["failure"] is None and rec["infra_error"] is None:
            rec["failure"] = horizon_reason(rec["steps"], rec["progress"], self.limit)  # ran out of steps
        n = max(rec["steps"], 1)
        rec.update(policy_ms=1000 * self.policy_s / n, env_ms=1000 * self.env_s / n,
                   wall_s=time.perf_counter() - self.t_start)
        if self.cfg.video and self.frames:
            rec["video"] = _write_video(Path(self.out), self.ep, self.frames, self.env.task.control_hz)
        return rec


def run_episode(ep: Episode, url: str, setup: TwinSetup, cfg: EvalConfig, out: str,
                owned: bool = False) -> dict[str, Any]:
    """One episode in this process's twin, always returning its record (see :class:`EpisodeRun`)."""
    run = EpisodeRun(ep, url, setup, cfg, out, owned)
    if not run.reachable():
        return run.rec
    env = _env(ep, setup)
    try:
        if run.connect():
            run.start(env, env.reset(seed=ep.seed))
            while (action := run.act()) is not None:
                t0 = time.perf_counter()
                result = env.step(action)
                if run.stepped(result, time.perf_counter() - t0):
                    break
    except BaseException:
        run.close()
        raise
    return run.finish()


def _host_frame(image: Any) -> np.ndarray:  # noqa: ANN401 - a numpy array or a torch tensor
    """A video frame of its own on the host: a device image (a torch view of a batch's device buffers, which the next
    render overwrites) copied there; a host one as it is (an observation's own)."""
    return image.cpu().numpy().copy() if hasattr(image, "cpu") else image


def _write_video(out: Path, ep: Episode, frames: list[np.ndarray], fps: float) -> str:
    from dexvla.data.video import VideoEncoder

    rel = Path("videos") / (ep.key.replace("/", "_") + ".mp4")
    (out / rel.parent).mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    with VideoEncoder(out / rel, w - w % 2, h - h % 2, fps) as enc:
        for f in frames:
            enc.write(np.ascontiguousarray(f[: h - h % 2, : w - w % 2]))
    return str(rel)


# ---------------------------------------------------------------------------------------------- a suite
def evaluate(submission: str | ServerProcess | ServerPool | InProcessPolicy, out: str | Path,
             cfg: EvalConfig | None = None, progress: bool = True) -> dict[str, Any]:
    """Evaluate a server URL, a :class:`ServerProcess`, a :class:`ServerPool` (its servers shared by ``cfg.workers``
    twin processes, at least one per server) or an :class:`InProcessPolicy` (its episodes run as the worlds of
    batches of twins, every world's request of a step answered by one batch) on ``cfg.suite``; resumes
    what ``out`` holds (with nothing left to run, without starting, loading or asking the policy). Returns the
    results (also written to ``out/results.json`` and ``out/report.html``). ``progress``: a bar on a terminal, a
    line every ~10 s elsewhere, nothing when False. ``out`` is created once the policy has answered."""
    from .report import write_report

    cfg = cfg or EvalConfig()
    out = Path(out)
    suite = get_suite(cfg.suite)
    episodes = suite.episodes(cfg.episodes, cfg.seed)
    local = submission if isinstance(submission, InProcessPolicy) else None
    if local is not None and (cfg.workers > 1 or cfg.ray is not None):
        raise ValueError(f"an in-process policy runs in the evaluator's process, not in {cfg.workers} worker "
                         f"processes or on Ray: use --worlds for episodes at a time")
    if any(is_external(e.task) for e in episodes) and (cfg.rrd or cfg.worlds > 1 or cfg.backend != "mujoco" or local):
        raise ValueError(f"suite {suite.name}: another project's benchmark runs in its own process, without rerun "
                         f"recordings, batches of twins or an in-process policy (drop --rrd / --worlds / --backend "
                         f"/ --in-process)")
    if isinstance(submission, ServerPool):
        _check_pool(submission, cfg)
    server = submission if isinstance(submission, (ServerProcess, ServerPool)) else None
    url = IN_PROCESS if local else "" if server else str(submission)  # a server's: once it has started
    done = read_records(out)
    todo = [e for e in episodes if e.key not in done or done[e.key]["infra_error"]]
    info = None if todo else _recorded_policy(out)  # all recorded: the policy as its server announced it
    if info is None and local is not None:
        info = local.info()
    elif info is None:
        url = server.ensure() if server else url
        if not wait_healthy(url, cfg.connect_timeout, cfg.token):
            raise ConnectionError(f"no policy server answers at {url}")
        info = PolicyClient(url, cfg.token, cfg.step_timeout).info()
    if cfg.scheme == "rtc" and not info.rtc:
        raise ValueError(f"scheme rtc: the policy ({info.policy}) does not do real-time chunking (its /v1/info says "
                         f"rtc false; the flow policies do): use --scheme async_blend")
    setup = twin_setup(info, cfg.controller, cfg.render_mode)
    meta = {"suite": suite.name, "episodes": [e.key for e in episodes], "policy": asdict(info),
            "twin": setup.to_json(), "scheme": cfg.scheme, "replan": cfg.replan, "max_steps": cfg.max_steps,
            "submission": server.identity if server else local.identity if local else str(submission),
            "backend": {"name": cfg.backend, "worlds": cfg.worlds, **({"in_process": True} if local else {}),
                        **({"cameras": "device"} if cfg.cameras_on_device else {})}}
    out.mkdir(parents=True, exist_ok=True)
    _check_same_evaluation(out, meta)
    log.info("%s: %d episodes, %d to run (%d done)", suite.name, len(episodes), len(todo), len(episodes) - len(todo))
    gone: list[str] = []  # a URL's server found unreachable (the episode): the rest is not attempted
    bar = Progress(f"eval {suite.name}", len(episodes), initial=len(episodes) - len(todo),
                   enabled=progress and bool(todo))

    def finished(rec: dict[str, Any]) -> None:
        append_record(out, rec)
        done[rec["key"]] = rec
        ok = sum(bool(done[e.key]["success"]) for e in episodes if e.key in done)
        bar.update(1, f"success {ok}/{sum(e.key in done for e in episodes)}")
        if isinstance(server, ServerProcess) and reason_kind(rec["failure"]) in BROKEN:
            server.stop()  # a hung or dead server we own: the next episode gets a fresh one (a pool's: _run_pool)
        if not server and reason_kind(rec["infra_error"]) == "unreachable":
            gone.append(rec["key"])

    with bar:
        batched = cfg.backend != "mujoco" or cfg.worlds > 1 or local is not None
        pooled = cfg.workers > 1 or isinstance(server, ServerPool)
        run = _run_batched if batched else _run_ray if cfg.ray is not None else _run_pool if pooled else _run_serial
        for ep in run(todo, server or local, url, setup, cfg, out, finished, lambda: bool(gone)):
            finished(_record(ep, url=url, infra_error=f"unreachable: not attempted, the policy server at {url} "
                                                      f"was unreachable at episode {gone[0]}"))
    records = [done[e.key] for e in episodes if e.key in done]
    results = summarize(records, {k: meta[k] for k in ("suite", "scheme", "submission", "twin")} |
                        {"policy": info.policy, "model": info.model})
    write_results(out, results)
    write_report(out, results)
    return results


def _check_pool(pool: ServerPool, cfg: EvalConfig) -> None:
    """A ValueError unless ``cfg`` runs a :class:`ServerPool`'s episodes in twin worker processes, one at least per
    server."""
    if refusal := pool_refusal(len(pool), workers=cfg.workers, worlds=cfg.worlds, backend=cfg.backend,
                               ray=cfg.ray is not None):
        raise ValueError(refusal)


POOL_NAMES = {"pool": "the pool of {n} policy servers", "workers": "workers", "worlds": "worlds", "backend": "backend",
              "ray": "ray"}  # pool_refusal's names: EvalConfig's fields


def pool_refusal(servers: int, *, workers: int, worlds: int, backend: str, ray: bool,
                 names: dict[str, str] | None = None) -> str | None:
    """Why a pool of ``servers`` policy servers cannot run an evaluation with these settings (None: it can): its
    episodes run in ``workers`` twin worker processes, one at least per server, not as a batch of twins in one
    process (``worlds`` > 1 or ``backend`` not mujoco) nor on Ray. One line naming the settings as ``names`` does
    (the keys of :data:`POOL_NAMES`, ``pool`` a format of ``n``; default EvalConfig's fields; the CLI gives its
    flags)."""
    k = {**POOL_NAMES, **(names or {})}
    pool = k["pool"].format(n=servers)
    if ray:
        return f"{k['ray']} puts a policy server on every GPU of the cluster itself: drop {pool}"
    if worlds > 1 or backend != "mujoco":
        return (f"{pool} spreads the episodes of twin worker processes ({k['workers']}) over the servers; "
                f"{k['worlds']} {worlds} on {k['backend']} {backend} is a batch of twins in one process: drop one")
    if workers < servers:
        return (f"{k['workers']} {workers} keeps {workers} of the {servers} policy servers busy: give at least "
                f"{servers} (default: {pool_workers(servers)})")
    return None


def pool_workers(servers: int) -> int:
    """Twin worker processes for ``servers`` policy servers: two per server (one steps its twin while the other's
    chunk is computed), at most this machine's cores, at least one per server."""
    return max(servers, min(2 * servers, os.cpu_count() or 1))


def _recorded_policy(out: Path) -> PolicyInfo | None:
    """The policy info ``out/eval.json`` recorded when the evaluation started (None if it has none)."""
    try:
        return PolicyInfo(**json.loads((out / META_FILE).read_text())["policy"])
    except (OSError, ValueError, KeyError, TypeError):  # no file, or one from before: ask the server
        return None


def _run_serial(todo, server, url, setup, cfg, out, finished, stopped) -> list[Episode]:  # noqa: ANN001
    """Runs ``todo`` in this process until ``stopped()``; returns the episodes not attempted."""
    for i, ep in enumerate(todo):
        if stopped():
            return todo[i:]
        try:
            rec = run_episode(ep, server.ensure() if server else url, setup, cfg, str(out), server is not None)
        except Exception as e:  # noqa: BLE001 - an evaluator bug is logged and recorded; the run goes on
            rec = _evaluator_error(ep, e)
        finished(rec)
    return []


def _run_pool(todo, server, url, setup, cfg, out, finished, stopped) -> list[Episode]:  # noqa: ANN001
    """Runs ``todo`` in ``cfg.workers`` processes, none started once ``stopped()``; returns those not attempted. A
    :class:`ServerPool`'s episodes each go to the server :meth:`ServerPool.pick` gives (noted in its record, and
    that server restarted for its next episode when it hung or died in it)."""
    servers = server if isinstance(server, ServerPool) else None
    pending: dict[Future, tuple[Episode, int | None, str]] = {}
    queue = list(todo)
    with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"), initializer=exit_with_parent,
                             initargs=(os.getpid(),)) as pool:
        while pending or (queue and not stopped()):
            while queue and len(pending) < cfg.workers and not stopped():
                ep = queue.pop(0)
                i, at = servers.pick() if servers else (None, server.ensure() if server else url)
                pending[pool.submit(run_episode, ep, at, setup, cfg, str(out), server is not None)] = ep, i, at
            ready, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in ready:
                ep, i, at = pending.pop(fut)
                try:
                    rec = fut.result()
                except Exception as e:  # noqa: BLE001 - an evaluator bug is logged and recorded; the run goes on
                    rec = _evaluator_error(ep, e)
                if servers is not None:
                    rec.update(server=i, gpu=servers.gpus[i])
                    servers.release(i, at, reason_kind(rec["failure"]) in BROKEN)
                finished(rec)
    return queue


def _run_ray(todo, server, url, setup, cfg, out, finished, stopped) -> list[Episode]:  # noqa: ANN001
    """Runs ``todo`` as Ray tasks on ``cfg.ray`` (:func:`dostwins.ray_fanout.run_eval`: each with :func:`run_episode`
    in a worker's twin, a lost worker's or node's episode run again and counted in its ``infra_retries``), none
    started once ``stopped()``; returns the episodes not attempted."""
    from ..ray_fanout import run_eval

    return run_eval(todo, server, url, setup, cfg, Path(out), finished, stopped)


def _run_batched(todo, server, url, setup, cfg, out, finished, stopped) -> list[Episode]:  # noqa: ANN001
    """Runs ``todo`` as the worlds of :class:`dostwins.sim.TwinBatch` es (one per task, robot and scene, up to
    ``cfg.worlds`` episodes at a time on ``cfg.backend``), asking the policy for every world's action of a step at
    once (a server's dynamic batching answers them together; an :class:`InProcessPolicy` as ``server`` answers
    them as one batch); returns the episodes not attempted. An exception in one world's episode (its reset, the
    policy's answer, its controller, task checks and rendering inside the batch's step, its record) is that episode's
    ``evaluator error``, as on the one-twin path, and its world takes the next episode; one in the batch's shared
    physics ends the evaluation."""
    from ..sim import TwinBatch

    local = server if isinstance(server, InProcessPolicy) else None
    server = None if local else server
    groups: dict[tuple, list[Episode]] = {}
    for ep in todo:
        groups.setdefault((ep.task, ep.robot, ep.scene), []).append(ep)
    left = list(todo)

    def failed(run: EpisodeRun, e: Exception) -> None:  # an evaluator bug in one episode, recorded as _run_serial does
        run.close()
        finished(_evaluator_error(run.ep, e))

    def over(run: EpisodeRun) -> None:  # the episode ended: its record
        try:
            rec = run.finish()
        except Exception as e:  # noqa: BLE001 - an evaluator bug is logged and recorded; the run goes on
            failed(run, e)
        else:
            finished(rec)

    # an in-process policy reads the device's images where they are (a recording's images are host arrays)
    device_images = cfg.cameras_on_device and local is not None and not cfg.rrd
    for (task, robot, scene), eps in groups.items():
        batch = TwinBatch(task, min(cfg.worlds, len(eps)), backend=cfg.backend, device=cfg.sim_device, robot=robot,
                          controller=setup.controller, views=setup.views, image_size=setup.size,
                          scene=scene or None, render_mode=setup.render_mode,
                          cameras_on_device=cfg.cameras_on_device, device_images=device_images)
        queue, running, starting = list(eps), {}, {}
        try:
            with ThreadPoolExecutor(min(32, batch.nworld)) as pool:
                while queue or running:
                    free = [w for w in range(batch.nworld) if w not in running]
                    while free and queue and not stopped():
                        ep = queue.pop(0)
                        left.remove(ep)
                        try:
                            run = EpisodeRun(ep, server.ensure() if server else url, setup, cfg, str(out),
                                             server is not None or local is not None, local)
                            if not run.reachable():
                                rec = run.rec
                            else:
                                rec = None if run.connect() else run.finish()
                        except Exception as e:  # noqa: BLE001 - an evaluator bug is logged and recorded
                            rec = _evaluator_error(ep, e)
                        if rec is None:
                            starting[free.pop(0)] = run
                        else:
                            finished(rec)
                    obs = batch.reset({w: r.ep.seed for w, r in starting.items()}, isolate=True)
                    for w, e in batch.failed.items():
                        failed(starting.pop(w), e)
                    for w, o in obs.items():
                        run = running[w] = starting.pop(w)
                        try:
                            run.start(batch.worlds[w], o)
                        except Exception as e:  # noqa: BLE001 - an evaluator bug is logged and recorded
                            failed(running.pop(w), e)
                    if not running:
                        if stopped():
                            return left
                        continue
                    if local is None:
                        asked = {w: pool.submit(r.act) for w, r in running.items()}
                    else:  # in process: every world that needs a chunk, then one batch, then those worlds again
                        asked = _ask_in_process(running, local)
                    actions = {}
                    for w, fut in asked.items():
                        try:
                            action = fut.result()
                        except Exception as e:  # noqa: BLE001 - an evaluator bug is logged and recorded
                            failed(running.pop(w), e)
                            continue
                        if action is None:
                            over(running.pop(w))
                        else:
                            actions[w] = action
                    t0 = time.perf_counter()
                    try:
                        results = batch.step(actions, isolate=True)
                    except Exception as e:  # TwinBatch.step's shared physics (a world's own fault is in
                        # batch.failed): the evaluation cannot go on
                        why = str(e).partition("\n")[0]
                        raise RuntimeError(f"{task}: the step of a batch of {batch.nworld} worlds on {cfg.backend} "
                                           f"failed ({len(actions)} episodes running, not recorded: a resume runs "
                                           f"them again): {type(e).__name__}: {why}") from e
                    dt = (time.perf_counter() - t0) / max(1, len(results))
                    for w, e in batch.failed.items():  # the world's controller, task checks or rendering raised
                        failed(running.pop(w), e)
                    for w, result in results.items():
                        try:
                            done = running[w].stepped(result, dt)
                        except Exception as e:  # noqa: BLE001 - an evaluator bug is logged and recorded
                            failed(running.pop(w), e)
                            continue
                        if done:
                            over(running.pop(w))
        except BaseException:
            for r in [*running.values(), *starting.values()]:
                r.close()
            raise
        finally:
            batch.close()
    return left


def _ask_in_process(running: dict[int, EpisodeRun], policy: InProcessPolicy) -> dict[int, Future]:
    """Every running world's action of this step, as futures (done), from one batch of the in-process ``policy``:
    each world's client asked, those that need a chunk (:class:`NeedChunk`) asked again once the batch of their
    requests (and of the background ones made meanwhile) is answered; their episodes' policy time takes the batch's."""
    out: dict[int, Future] = {}
    waiting = []
    for w, run in running.items():
        fut = out[w] = Future()
        try:
            if not run.observe():
                fut.set_result(None)
                continue
            fut.set_result(run.ask())
        except NeedChunk:
            waiting.append(w)
        except Exception as e:  # noqa: BLE001 - the caller records it as that episode's evaluator error
            fut.set_exception(e)
    seconds = policy.answer()
    for w in waiting:
        run = running[w]
        run.policy_s += seconds
        try:
            out[w].set_result(run.ask())
        except Exception as e:  # noqa: BLE001 - the caller records it as that episode's evaluator error
            out[w].set_exception(e)
    return out


def _evaluator_error(ep: Episode, e: Exception) -> dict[str, Any]:
    """The record of an episode the evaluator itself failed to run (a bug, not the policy's doing): logged,
    recorded, run again on resume."""
    log.error("episode %s: evaluator error", ep.key, exc_info=e)
    return _record(ep, infra_error=f"evaluator error: {type(e).__name__}: {e}")


def _record(ep: Episode, **fields: Any) -> dict[str, Any]:
    """An episode's record before (or without) running it: not a success, no steps, run once (``infra_retries``:
    the attempts of it that a lost worker or node ended, on Ray)."""
    return {"key": ep.key, **asdict(ep), "success": False, "steps": 0, "progress": {}, "failure": None,
            "infra_error": None, "video": None, "infra_retries": 0, **fields}


def _check_same_evaluation(out: Path, meta: dict[str, Any]) -> None:
    path = out / META_FILE
    if path.exists():
        old = json.loads(path.read_text())
        new = json.loads(json.dumps(meta))  # tuples as the file holds them
        old["twin"] = {"render_mode": None, **old.get("twin", {})}  # folders from before render modes
        for k in ("suite", "episodes", "submission", "max_steps", "twin"):
            if old.get(k) != new.get(k):
                raise ValueError(f"{out}: holds an evaluation with another {k} ({path}); use a new --out")
    else:
        path.write_text(json.dumps(meta, indent=2))
