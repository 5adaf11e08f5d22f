"""``dostwins collect``: run a task's scripted expert and record successful episodes as Dexdata.

Episode ``i`` of a run uses seed ``seed + i``; it is written as ``ep_<i>`` with its seed, task, robot,
controller and scene in the dataset's per-episode records. Every attempt (success or not) is logged in
``<out>/collect_log.jsonl``, so re-running the same command skips what is done and a failed expert
episode is counted, not retried and not written. With ``workers > 1`` episodes run in worker processes
that simulate, render and encode their own videos; the parent only commits them to the dataset. The
workers exit when the parent dies, even by SIGKILL (:func:`dostwins.tied.exit_with_parent`). With ``ray``
episodes run as Ray tasks across a cluster's nodes (:mod:`dostwins.ray_fanout`): the same :func:`run_episode`
in each Ray worker, the videos sent back to the parent, which commits them as it commits a worker process's; an
episode whose worker or node was lost is run again (its ``infra_retries`` in the log).

``meta.json`` says what the recorded actions are in ``action_meaning``: ``absolute`` for ``ee_abs`` (the
default controller) and ``joint``, ``delta`` for ``ee_delta`` (per-step changes, learned as stored by
``action.mode=auto``; ``dexvla data stats`` and the Exp refuse to difference them again). Its ``collect``
section records the run's settings (``image_size`` as ``[width, height]``), so a different run into the folder is
refused.
Off a terminal progress is a plain line every ~10 s (:class:`dexvla.progress.Progress`).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
import shutil
import tempfile
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from dexvla.data.errors import DexdataError
from dexvla.data.fsio import BadLine, append_line, read_jsonl
from dexvla.data.imagesize import ImageSize
from dexvla.data.imagesize import image_size as as_image_size
from dexvla.data.meta import CameraSpec, DatasetMeta, VideoSettings, read_meta
from dexvla.data.video import VideoEncoder
from dexvla.data.writer import DexdataWriter

from dexvla.progress import Progress
from .external import is_external
from .robots.controllers import DEFAULT_CONTROLLER, controller_class
from .tasks.action_noise import ActionNoise, NoiseSpec, perturbed_dims
from .tied import exit_with_parent

LOG_FILE = "collect_log.jsonl"
EXPERT_FAILED = "the expert did not succeed within the horizon"


@dataclass(frozen=True)
class CollectConfig:
    task: str
    robot: str | None = None
    controller: str = DEFAULT_CONTROLLER  # joint | ee_delta | ee_abs (dostwins.robots.controllers.CONTROLLERS)
    episodes: int = 10
    seed: int = 0
    image_size: ImageSize | None = None  # every view's size; None: the scene's camera sizes
    views: tuple[str, ...] | None = None
    record_sim: bool = True  # the per-line "sim" key (what exact replay needs)
    scene: str | None = None  # a variant of the task's scene (file under assets/scenes/); None: the task's
    render_mode: str | None = None  # mesh | splat | hybrid for every camera; None: each camera's own (the scene's)
    backend: str = "mujoco"  # physics: mujoco (MuJoCo C, one twin per worker) | mjwarp (dostwins.sim, batched)
    worlds: int = 1  # twins stepped together in one batch (with backend mjwarp; mujoco runs a batch too)
    device: str | None = None  # the mjwarp backend's Warp device (default cuda when present, else cpu)
    cameras_on_device: bool = False  # mjwarp: every world's views rendered on the device (DeviceCameras)
    noise: NoiseSpec = NoiseSpec()  # executed actions perturbed, the expert's recorded (dostwins.tasks.action_noise)

    def __post_init__(self) -> None:
        from .sim.options import check_backend

        as_image_size(self.image_size, "CollectConfig.image_size")
        controller_class(self.controller)
        check_backend(self.backend, self.worlds, "CollectConfig")
        if not isinstance(self.noise, NoiseSpec):
            raise ValueError(f"CollectConfig.noise must be a NoiseSpec, got {type(self.noise).__name__}")
        if self.cameras_on_device and self.backend != "mjwarp":
            raise ValueError(f"CollectConfig.cameras_on_device renders the mjwarp backend's worlds, not "
                             f"{self.backend!r}'s")


@dataclass
class CollectReport:
    attempted: int = 0
    succeeded: int = 0
    failed: int = 0
    skipped: int = 0  # done by an earlier run
    infra_retries: int = 0  # on Ray: attempts of episodes that a lost worker or node ended (those episodes re-ran)
    seconds: float = 0.0
    failures: list[dict[str, Any]] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------- worker side
def _env(cfg: CollectConfig):  # noqa: ANN202
    if is_external(cfg.task):  # another project's benchmark, in its own process (dostwins.external)
        from .external.sideenv import cached_side_env

        return cached_side_env(cfg.task, cfg.views, cfg.image_size)
    from .env import cached_env

    return cached_env(cfg.task, robot=cfg.robot, controller=cfg.controller, views=cfg.views,
                      image_size=cfg.image_size, scene=cfg.scene, render_mode=cfg.render_mode)


def dataset_meta(cfg: CollectConfig) -> DatasetMeta:
    """The Dexdata metadata of a collection run (builds an env without rendering to read the layout)."""
    if is_external(cfg.task):
        env = _env(cfg)
        env.reset(seed=cfg.seed)  # the benchmark's rate and layout, from its first episode
        return env_dataset_meta(env, cfg)
    from .env import TwinEnv

    env = TwinEnv(cfg.task, robot=cfg.robot, controller=cfg.controller, views=cfg.views,
                  image_size=cfg.image_size, render=False, scene=cfg.scene)
    return env_dataset_meta(env, cfg)


def env_dataset_meta(env: Any, cfg: CollectConfig) -> DatasetMeta:
    """The Dexdata metadata of episodes recorded from ``env`` (a :class:`~dostwins.env.TwinEnv` built as ``cfg``
    says; also what the viewer's teleoperation records with)."""
    c = env.controller
    cams = [CameraSpec(v, height=size.height, width=size.width) for v, (_cam, size) in env.views.items()]
    state_names, action_names = c.state_names(), c.action_names()
    return DatasetMeta(
        fps=env.task.control_hz, cameras=cams, robot=env.robot.name, state_names=state_names,
        action_names=action_names, non_delta_dims=c.gripper_dims(),
        periodic_dims=[i for i in c.periodic_dims() if i < len(action_names)] if c.meaning != "delta" else [],
        video=VideoSettings(), action_meaning=c.meaning,
        extra={"collect": {"task": cfg.task, "robot": env.robot.name, "controller": cfg.controller,
                           "views": list(env.views), "image_size": cfg.image_size.to_wh() if cfg.image_size else None,
                           "seed": cfg.seed, "record_sim": cfg.record_sim,
                           **({"scene_file": cfg.scene} if cfg.scene else {}),
                           **({"render_mode": cfg.render_mode} if cfg.render_mode else {}),
                           **({"backend": cfg.backend} if cfg.backend != "mujoco" else {}),
                           **({"cameras": "device"} if cfg.cameras_on_device else {}),
                           **({"action_noise": {"sigma": cfg.noise.sigma, "steps": cfg.noise.steps}}
                              if cfg.noise.enabled else {})},
               "generator": "dostwins collect", "scene": env.scene.spec.name})


def step_line(env: Any, obs: dict[str, Any], action: np.ndarray, record_sim: bool = True
              ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Before stepping ``env`` (a TwinEnv) by ``action`` from observation ``obs``: the episode line of this step
    (``state``, ``action``, ``prompt``) and, with ``record_sim``, the state the action is taken in."""
    line = {"state": obs["state"].tolist(), "action": np.asarray(action, dtype=np.float32).tolist(),
            "prompt": obs["prompt"]}
    return line, env.sim_state() if record_sim else None


def finish_line(env: Any, line: dict[str, Any], sim: dict[str, Any] | None) -> dict[str, Any]:
    """After the step: the line's ``sim`` key, the state before plus the joint targets the action became
    (``target``)."""
    if sim is not None:
        sim["target"] = np.concatenate(env.last_targets).tolist()
        line["sim"] = sim
    return line


def record_step(env: Any, obs: dict[str, Any], action: np.ndarray, record_sim: bool = True
                ) -> tuple[dict[str, Any], tuple[dict[str, Any], float, bool, bool, dict[str, Any]]]:
    """Step ``env`` by ``action`` from ``obs``: (the episode line of this step, what ``env.step`` returned)."""
    line, sim = step_line(env, obs, action, record_sim)
    result = env.step(action)
    return finish_line(env, line, sim), result


class _Attempt:
    """One expert episode being recorded from a twin (a lone env, or a world of a batch): its videos, lines and
    rerun recording; :func:`run_episode` and the batched path step it the same way."""

    def __init__(self, cfg: CollectConfig, index: int, env: Any, obs: dict[str, Any], workdir: str,
                 rrd: str | None = None, expert: bool = True):
        """``expert``: this attempt runs its own expert (:meth:`act`); a batch's attempts are given the actions of
        the batch's experts (:meth:`record`)."""
        self.cfg, self.index, self.env, self.obs = cfg, index, env, obs
        self.seed = cfg.seed + index
        self.t0 = time.perf_counter()
        self.expert = env.expert() if expert else None
        self.out = Path(workdir) / f"ep{index}"
        self.out.mkdir(parents=True, exist_ok=True)
        self.encoders = {v: VideoEncoder(self.out / f"{v}.mp4", size.width, size.height, env.task.control_hz)
                         for v, (_cam, size) in env.views.items()}
        self.lines: list[dict[str, Any]] = []
        self.info: dict[str, Any] = {"success": False, "progress": {}}
        self.recording = None
        if rrd is not None:
            from .rrd import TwinEpisodeRecording

            name = f"ep_{index:06d}"
            self.recording = TwinEpisodeRecording(Path(rrd) / f"{name}.rrd", env, f"collect {cfg.task} {name}")
        self._pending: tuple[dict[str, Any], dict[str, Any] | None] | None = None
        self.noise = None
        if cfg.noise.enabled:
            c = env.controller
            self.noise = ActionNoise(cfg.noise, perturbed_dims(c.action_names(), c.name), self.seed)

    def act(self) -> np.ndarray:
        """The expert's next action, the current frame written and the state it is taken in kept."""
        return self.record(self.expert.act(self.env))

    def record(self, action: np.ndarray) -> np.ndarray:
        """``action`` (the expert's for the current observation) recorded: the current frame written and the state
        it is taken in kept; returns the action to execute (``action``, or with the run's noise added; then the
        line's ``sim`` key holds it as ``executed``, what an exact replay steps by)."""
        executed = action if self.noise is None else self.noise.apply(action)
        if self.recording is not None:
            self.recording.step(len(self.lines), self.obs, executed)
        for v, enc in self.encoders.items():
            enc.write(self.obs["images"][v])
        line, sim = step_line(self.env, self.obs, action, self.cfg.record_sim)
        if sim is not None and self.noise is not None:
            sim["executed"] = np.asarray(executed, dtype=np.float32).tolist()
        self._pending = line, sim
        return executed

    def stepped(self, result: tuple[dict[str, Any], float, bool, bool, dict[str, Any]]) -> bool:
        """Take what the step returned; True when the episode is over."""
        self.lines.append(finish_line(self.env, *self._pending))
        self.obs, _r, terminated, truncated, self.info = result
        return bool(terminated or truncated or len(self.lines) >= self.env.task.horizon)

    def close(self) -> None:
        for enc in self.encoders.values():
            enc.close()
        if self.recording is not None:
            self.recording.step(len(self.lines), self.obs)  # the state the last action led to
            self.recording.close()
            self.recording = None

    def result(self) -> dict[str, Any]:
        self.close()
        env = self.env
        result = {"index": self.index, "seed": self.seed, "success": bool(self.info["success"]),
                  "steps": len(self.lines), "progress": self.info["progress"],
                  "seconds": round(time.perf_counter() - self.t0, 3)}
        if not result["success"]:
            shutil.rmtree(self.out, ignore_errors=True)
            result["reason"] = EXPERT_FAILED
            return result
        result.update(videos={v: str(self.out / f"{v}.mp4") for v in self.encoders}, lines=self.lines,
                      episode_meta={"seed": self.seed, "task": self.cfg.task, "robot": env.robot.name,
                                    "controller": self.cfg.controller, "scene": env.scene.spec.name,
                                    "variables": env.task.vars})
        return result


def _crashed(cfg: CollectConfig, index: int, e: Exception) -> dict[str, Any]:
    return {"index": index, "seed": cfg.seed + index, "success": False, "steps": 0,
            "reason": f"{type(e).__name__}: {e}", "traceback": "".join(traceback.format_exception(e, limit=5))}


def run_episode(cfg: CollectConfig, index: int, workdir: str, rrd: str | None = None) -> dict[str, Any]:
    """Simulate one expert episode; on success its videos are encoded under ``workdir``. ``rrd``: a folder for a
    rerun recording of the attempt, ``ep_<index>.rrd`` (success or not: a failed attempt is worth a look)."""
    attempt = None
    try:
        env = _env(cfg)
        attempt = _Attempt(cfg, index, env, env.reset(cfg.seed + index), workdir, rrd)
        while not attempt.stepped(env.step(attempt.act())):
            pass
        return attempt.result()
    except Exception as e:  # noqa: BLE001 - a crash in one episode is recorded; the run goes on
        if attempt is not None:
            attempt.close()
        return _crashed(cfg, index, e)


def run_batched(cfg: CollectConfig, todo: list[int], workdir: str, rrd: str | None = None
                ) -> Iterator[dict[str, Any]]:
    """The episodes ``todo`` on ``cfg.worlds`` worlds of one :class:`dostwins.sim.TwinBatch` on ``cfg.backend``
    (stepped together; a world that finishes takes the next episode; the worlds' experts one
    :class:`~dostwins.tasks.batched_expert.ExpertBatch`), each result as :func:`run_episode`'s: an exception in one
    world's episode (its reset, its expert's plan, its recording) is that attempt's crash and its world takes the next
    episode (:meth:`TwinBatch.step` with ``isolate``: also its controller's, task's or renderer's); one in the batch's
    shared physics or the batched experts' arithmetic ends the run."""
    from .sim import TwinBatch
    from .tasks.batched_expert import ExpertBatch

    batch = TwinBatch(cfg.task, min(cfg.worlds, len(todo)), backend=cfg.backend, device=cfg.device,
                      robot=cfg.robot, controller=cfg.controller, views=cfg.views, image_size=cfg.image_size,
                      scene=cfg.scene, render_mode=cfg.render_mode, cameras_on_device=cfg.cameras_on_device)
    experts = ExpertBatch(batch.worlds)
    queue, running = list(todo), {}
    try:
        while queue or running:
            free = [w for w in range(batch.nworld) if w not in running][: len(queue)]
            if free:
                starts = {w: queue.pop(0) for w in free}
                obs = batch.reset({w: cfg.seed + i for w, i in starts.items()}, isolate=True)
                errors = dict(batch.failed)
                for w, o in obs.items():
                    try:
                        experts.begin(w)
                        running[w] = _Attempt(cfg, starts[w], batch.worlds[w], o, workdir, rrd, expert=False)
                    except Exception as e:  # noqa: BLE001 - a crash in one episode is recorded; the run goes on
                        errors[w] = e
                for w, e in errors.items():
                    yield _crashed(cfg, starts[w], e)
            given, failed = experts.act(list(running))  # every world's expert at once; a world's plan may raise
            actions, crashed = {}, [_given_up(running[w], e) for w, e in failed.items()]
            for w in [w for w in running if w in given]:
                try:
                    actions[w] = running[w].record(given[w])
                except Exception as e:  # noqa: BLE001 - a crash in one episode is recorded; the run goes on
                    crashed.append(_given_up(running[w], e))
            for w in running.keys() - actions.keys():
                del running[w]
            yield from crashed
            try:
                out = batch.step(actions, isolate=True)
            except Exception as e:  # TwinBatch.step's shared physics (a world's own fault is in batch.failed): the
                # run cannot go on
                why = str(e).partition("\n")[0]
                raise RuntimeError(f"{cfg.task}: the step of a batch of {batch.nworld} worlds on {cfg.backend} failed "
                                   f"({len(actions)} episodes running, not logged: a re-run retries them): "
                                   f"{type(e).__name__}: {why}") from e
            for w, e in batch.failed.items():  # the world's controller, task checks or rendering raised
                yield _given_up(running.pop(w), e)
            for w, result in out.items():
                attempt = running[w]
                try:
                    if not attempt.stepped(result):
                        continue
                    res = attempt.result()
                except Exception as e:  # noqa: BLE001 - a crash in one episode is recorded; the run goes on
                    res = _given_up(attempt, e)
                del running[w]
                yield res
    finally:
        for a in running.values():
            a.close()
        batch.close()


def _given_up(attempt: _Attempt, e: Exception) -> dict[str, Any]:
    """An attempt that raised, recorded as :func:`run_episode` records it."""
    attempt.close()
    return _crashed(attempt.cfg, attempt.index, e)


# ---------------------------------------------------------------------------------------------- parent side
def _done(out: Path) -> dict[int, dict]:
    """Attempts an earlier run logged (a torn last line, from a crash while appending, is ignored)."""
    path = out / LOG_FILE
    if not path.exists():
        return {}
    try:
        records = read_jsonl(path)
    except BadLine as e:
        raise DexdataError(path, "not a collect log line", e.line) from None
    done = {}
    for i, rec in records:
        try:
            done[int(rec["index"])] = rec
        except (KeyError, TypeError, ValueError):
            raise DexdataError(path, "not a collect log line", i) from None
    return done


def _check_same_run(out: Path, meta: DatasetMeta) -> None:
    old = read_meta(out)
    if old is None:
        return
    before, now = old.extra.get("collect"), meta.extra.get("collect")
    if before != now:
        raise DexdataError(out / "meta.json", f"was collected with {before}, this run asks for {now}; "
                                              f"use another --out")


def collect(cfg: CollectConfig, out: str | Path, workers: int = 1, progress: bool = True,
            rrd: str | Path | None = None, ray: str | None = None, ray_cpus: int | None = None) -> CollectReport:
    """Run ``cfg`` into the dataset ``out`` (created, or resumed); ``progress``: a bar on a terminal, a line
    every ~10 s elsewhere (:class:`~dexvla.progress.Progress`), nothing when False; ``rrd``: a folder for a rerun
    recording of every episode attempted, ``ep_<i>.rrd`` (:mod:`dostwins.rrd`); ``ray``: the episodes as Ray tasks
    on the cluster at that address, or with "" on a local Ray instance of ``ray_cpus`` CPUs (default: this
    machine's) (:mod:`dostwins.ray_fanout`)."""
    out = Path(out)
    if cfg.episodes < 1:
        raise ValueError("episodes must be >= 1")
    if cfg.seed < 0:
        raise ValueError(f"seed must be >= 0, got {cfg.seed}")
    if workers > 1 and (cfg.backend != "mujoco" or cfg.worlds > 1):
        raise ValueError(f"workers is {workers} with worlds {cfg.worlds} on {cfg.backend}: a batch of twins runs in "
                         f"one process; use workers or worlds, not both")
    if ray is not None and (workers > 1 or cfg.worlds > 1 or cfg.backend != "mujoco"):
        raise ValueError(f"ray with workers {workers}, worlds {cfg.worlds} on {cfg.backend}: on Ray every episode is "
                         f"a task with a twin of its own; use ray, workers or worlds")
    if ray_cpus is not None and (ray != "" or ray_cpus < 1):
        raise ValueError(f"ray_cpus ({ray_cpus}) is the CPUs (>= 1) of a local Ray instance (ray \"\"), not of "
                         f"{'a cluster' if ray else 'no Ray'}")
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    if is_external(cfg.task):
        if rrd is not None or cfg.worlds > 1 or cfg.backend != "mujoco":
            raise ValueError(f"{cfg.task}: another project's benchmark runs in its own process, without rerun "
                             f"recordings or batches of twins (drop --rrd / --worlds / --backend)")
        cfg = replace(cfg, record_sim=False)  # its simulator's state is not a twin's
    meta = dataset_meta(cfg)
    out.mkdir(parents=True, exist_ok=True)
    _check_same_run(out, meta)
    done = {i for i, r in _done(out).items() if r.get("success") or r.get("reason") == EXPERT_FAILED}
    done |= {int(p.stem[3:]) for p in (out / "jsonl").glob("ep_*.jsonl") if p.stem[3:].isdigit()}  # written
    todo = [i for i in range(cfg.episodes) if i not in done]  # crashed attempts are retried
    rep = CollectReport(skipped=cfg.episodes - len(todo))
    t0 = time.perf_counter()
    with DexdataWriter(out, meta) as writer:  # holds the dataset's lock: earlier runs' scratch folders are ours
        for stale in out.glob(".collect-*"):
            shutil.rmtree(stale, ignore_errors=True)
        with tempfile.TemporaryDirectory(prefix=".collect-", dir=out) as work:
            with Progress(f"collect {cfg.task}", cfg.episodes, initial=rep.skipped, enabled=progress) as bar:
                _collect_into(writer, cfg, todo, work, workers, bar, out, rep, None if rrd is None else str(rrd),
                              ray, ray_cpus)
    rep.seconds = time.perf_counter() - t0
    return rep


def _collect_into(writer, cfg, todo, work, workers, bar, out, rep, rrd=None, ray=None,  # noqa: ANN001
                  ray_cpus=None) -> None:  # noqa: ANN001
    for res in _results(cfg, todo, work, workers, rrd, ray, ray_cpus):
        rep.attempted += 1
        rep.infra_retries += res.get("infra_retries", 0)
        if res["success"]:
            commit_episode(writer, f"ep_{res['index']:06d}", res["episode_meta"], res["videos"], res["lines"])
            rep.succeeded += 1
        else:
            rep.failed += 1
            rep.failures.append({k: res[k] for k in ("index", "seed", "reason") if k in res})
        log = {k: res[k] for k in ("index", "seed", "success", "steps", "seconds", "progress", "reason",
                                   "infra_retries") if k in res}
        append_line(out / LOG_FILE, json.dumps(log))
        bar.update(1, f"{rep.succeeded} written, {rep.failed} failed")


def _results(cfg: CollectConfig, todo: list[int], work: str, workers: int, rrd: str | None = None,
             ray: str | None = None, ray_cpus: int | None = None) -> Iterator[dict[str, Any]]:
    if (cfg.backend != "mujoco" or cfg.worlds > 1) and todo:
        yield from run_batched(cfg, todo, work, rrd)
        return
    if ray is not None and todo:
        from .ray_fanout import run_collect

        yield from run_collect(cfg, todo, work, rrd, ray, ray_cpus)
        return
    if workers <= 1 or len(todo) <= 1:
        for i in todo:
            yield run_episode(cfg, i, work, rrd)
        return
    # fresh processes (spawn): no inherited GL or FFmpeg state; a worker that dies (a segfault in a
    # native library) fails its episodes instead of hanging the run; workers exit when this process dies
    # (the resource tracker then sees its pipe close and exits too)
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=exit_with_parent,
                             initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(run_episode, cfg, i, work, rrd): i for i in todo}
        for fut in as_completed(futures):
            try:
                yield fut.result()
            except BrokenProcessPool:
                i = futures[fut]
                yield {"index": i, "seed": cfg.seed + i, "success": False, "steps": 0,
                       "reason": "the worker process died (it is retried on the next run)"}


def commit_episode(writer: DexdataWriter, name: str, episode_meta: dict[str, Any], videos: dict[str, str],
                   lines: list[dict[str, Any]]) -> None:
    """Commit one recorded episode: its encoded videos (view -> mp4 path, attached without re-encoding) and
    the lines :func:`record_step` made."""
    with writer.episode(name=name, meta=episode_meta) as ep:
        for view, path in videos.items():
            ep.attach_video(view, Path(path))
        for line in lines:
            extra = {"sim": line["sim"]} if "sim" in line else {}
            ep.add_frame(images={}, state=line["state"], action=line["action"], prompt=line["prompt"], **extra)
