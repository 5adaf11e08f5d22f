"""The ``dostwins`` command: robots, tasks, data collection, evaluation, rendering.

One convention per thing, in every command: ``--size W H`` is width then height (``--size 640 480`` is
640x480, as ``dexvla data generate`` takes it too); a camera is named by its view name (``wrist``, as
datasets and ``dostwins tasks -v`` name it) or by its name in the model (``robot/wrist``); depth is 0 where
nothing is seen, in every render mode. Defaults and choices come from the configs (``CollectConfig``,
``EvalConfig``, the controller registry), not from this file.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from . import __version__
from .scene.spec import RENDER_MODES

if TYPE_CHECKING:
    from dexvla.data.imagesize import ImageSize

    from .eval.runner import EvalConfig

EXIT_NOT_RUN = 4  # `dostwins eval`: episodes left unscored by the infrastructure (see the eval parser's epilog)
SIZE_HELP = "width and height in pixels, as in every command: --size 640 480 is 640x480"
PROGRESS_HELP = ("Progress goes to stderr: a bar on a terminal; elsewhere (a log file, nohup, SLURM) a plain line "
                 "every ~10 s (DEXVLA_PROGRESS_S sets the interval).")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dostwins",
                                description="DOS-Twins: Real2Sim digital twins for evaluating robot policies.")
    p.add_argument("--version", action="version", version=f"dostwins {__version__}")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND", required=True)

    from .collect import CollectConfig
    from .tasks.action_noise import NoiseSpec
    from .robots.controllers import CONTROLLERS, DEFAULT_CONTROLLER

    q = sub.add_parser("robots", help="list the robot registry (one name per line; -v for details)")
    q.add_argument("-v", "--verbose", action="store_true")
    q.set_defaults(func=_robots)

    q = sub.add_parser("tasks", help="list the task registry (one id per line; -v for details, and whether each "
                                     "runs on the mjwarp backend)")
    q.add_argument("-v", "--verbose", action="store_true")
    q.set_defaults(func=_tasks)

    q = sub.add_parser("collect", help="record scripted-expert demonstrations of a task as a Dexdata dataset",
                       description="Run the task's scripted expert and write the successful episodes to a Dexdata "
                                   "dataset. Episode i uses seed SEED+i; re-running the command skips episodes "
                                   "already attempted (see OUT/collect_log.jsonl); failed episodes are counted, "
                                   "not written.",
                       epilog=PROGRESS_HELP)
    q.add_argument("--task", required=True, help="task id (see `dostwins tasks`)")
    c = CollectConfig(task="")
    q.add_argument("--robot", help="robot name (default: the task's first robot)")
    q.add_argument("--controller", default=c.controller, choices=list(CONTROLLERS),
                   help=f"action space recorded (default: {c.controller}: absolute targets; ee_delta records "
                        f"per-step changes, which meta.json's action_meaning says and the default action.mode=auto "
                        f"of an Exp learns as stored)")
    q.add_argument("--episodes", type=int, default=c.episodes, help=f"episodes to attempt (default: {c.episodes})")
    q.add_argument("--seed", type=int, default=c.seed, help=f"seed of episode 0 (default: {c.seed})")
    q.add_argument("--out", type=Path, required=True, help="dataset folder (created or resumed)")
    q.add_argument("--workers", type=int, default=1, help="parallel worker processes (default: 1)")
    q.add_argument("--size", type=int, nargs=2, metavar=("W", "H"),
                   help=f"every view's image {SIZE_HELP} (default: each camera's size in the scene)")
    q.add_argument("--scene", help="a variant of the task's scene: a file under assets/scenes/ or a path")
    q.add_argument("--no-sim", action="store_true", help="do not record the per-frame simulator state")
    q.add_argument("--rrd", nargs="?", const="", metavar="DIR",
                   help="also write a rerun recording of every attempted episode: DIR/ep_<i>.rrd (DIR default "
                        "OUT/rrd) (default: none)")
    q.add_argument("--render-mode", choices=RENDER_MODES,
                   help="render every camera as meshes, gaussian splats or both (default: each camera's own mode)")
    n = NoiseSpec()
    q.add_argument("--action-noise", type=float, default=n.sigma, metavar="SIGMA",
                   help="execute the expert's actions with correlated noise of this standard deviation on the tool's "
                        "position (metres; joint controller: radians) while recording the expert's actions, so the "
                        "demos show the expert correcting from states off its path (noise injection, as in DART); "
                        "the executed actions are in each line's sim key (default: 0, none)")
    q.add_argument("--noise-steps", type=float, default=n.steps, metavar="K",
                   help=f"correlation time of the noise in control steps (default: {n.steps:g})")
    _add_backend_args(q, "episodes")
    _add_ray_args(q)
    q.set_defaults(func=_collect)

    q = sub.add_parser("render", help="render one frame of a twin scene's camera (mesh, splat or hybrid)",
                       description="Render one camera of a twin scene to a PNG: mesh (MuJoCo's renderer), splat "
                                   "(gaussian splats: the scene's scans, and splats made from the meshes of every "
                                   "other body) or hybrid (scans as splats, the rest as meshes, composited by "
                                   "depth). The scene is reset with --seed first (layout and randomization).",
                       epilog="Warp's start-up banner (splat and hybrid modes) is shown only with DOSTWINS_VERBOSE=1.")
    q.add_argument("scene", help="scene name under assets/scenes/ (e.g. pick_cube) or a scene .toml path")
    q.add_argument("--camera", help="view name as datasets name it (front, wrist) or the camera's name in the model "
                                    "(robot/wrist) (default: the scene's first camera)")
    q.add_argument("--mode", choices=RENDER_MODES, help="render mode (default: the camera's own)")
    q.add_argument("--seed", type=int, default=0, help="reset seed (default: 0)")
    q.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help=f"image {SIZE_HELP} (default: the camera's)")
    q.add_argument("--out", type=Path, required=True, help="RGB image to write (.png)")
    q.add_argument("--depth", type=Path, help="also write z depth as a 16-bit PNG in millimetres (0 where nothing "
                                              "is seen, in every mode; beyond 65.535 m: 65535)")
    q.add_argument("--device", help="Warp device for splats: cpu or cuda:0 (default: Warp's default)")
    q.set_defaults(func=_render)

    q = sub.add_parser("splat", help="build a twin's appearance from a scanned 3DGS .ply (splat import ...)")
    ssub = q.add_subparsers(dest="splat_cmd", metavar="SUBCOMMAND", required=True)
    q = ssub.add_parser("import", help="register a scan to the scene's robot, split it by body, write .ply files",
                        description="Register a scanned 3DGS .ply of the real cell (its own frame and scale; the "
                                    "robot at a known joint configuration) to the sim robot's surface, label every "
                                    "gaussian with the body it lies on (robot links, objects) or the world "
                                    "(background), and write each group in its body's frame to OUT/<body>.ply, "
                                    "with the [[splats]] entries for the scene file in OUT/splats.toml.")
    q.add_argument("scan", type=Path, help="the scanned .ply")
    q.add_argument("--scene", required=True, help="scene name under assets/scenes/ or a scene .toml path")
    q.add_argument("--out", type=Path, required=True, help="folder for the per-body .ply files (e.g. under assets/)")
    q.add_argument("--qpos", type=float, nargs="+", help="the robot's arm joint positions in the scan (default: home)")
    q.add_argument("--scale", type=float, help="a guess of sim metres per scan unit (default: searched)")
    q.add_argument("--margin", type=float, default=0.01, help="max distance (m) from a body's surface (default: 0.01)")
    from .render.scan_import import MIN_COVERAGE

    q.add_argument("--min-coverage", type=float, default=MIN_COVERAGE,
                   help=f"share of the robot's surface the registered scan must match, else the scan does not "
                        f"register and nothing is written (default: {MIN_COVERAGE})")
    q.set_defaults(func=_splat_import)

    from dexvla.serve.client import SCHEMES

    from .eval.runner import EvalConfig
    from .eval.suites import EVAL_SEED

    d = EvalConfig()
    q = sub.add_parser("eval", help="score a checkpoint or a policy server on a suite (or: eval compare A B)",
                       description="Evaluate SUBMISSION (a checkpoint folder, served in a child process, the "
                                   "http:// URL of a running policy server, or openpi://HOST:PORT, an openpi policy "
                                   "server) on a suite of seeded twin episodes. "
                                   "Every finished episode is appended to OUT/episodes.jsonl, so re-running the "
                                   "command resumes; OUT/results.json and OUT/report.html hold the summary. "
                                   "`dostwins eval compare A B` puts two results (folders or results.json) "
                                   "side by side, with the difference's 95% interval (Newcombe) and the verdict "
                                   "it supports: 'B is better', 'A is better' or 'not distinguishable'. "
                                   "Several checkpoint folders (`dostwins eval CKPT_A CKPT_B ...`) are evaluated one "
                                   "after another, each into OUT/<its folder name> with results of its own and all "
                                   "the servers (--gpus N: all N GPUs) to itself, so that every GPU serves one model "
                                   "at a time; a checkpoint that is refused is reported and the next one runs; "
                                   "rerunning the command resumes each.",
                       epilog=f"Exit status: 0 every episode scored; 2 bad arguments or input (no policy server "
                              f"at the start, OUT holds another evaluation); 3 an evaluator bug; {EXIT_NOT_RUN} "
                              f"episodes not run: the policy server at the URL was unreachable or went away (or "
                              f"the evaluator failed on them); they are reported apart, not counted in the "
                              f"success rate, and rerunning with --resume runs them; 130 interrupted. Several "
                              f"checkpoints: 2 if any was refused, else {EXIT_NOT_RUN} if any left episodes not "
                              f"run. {PROGRESS_HELP}")
    q.add_argument("submission", nargs="?",
                   help="checkpoint folder, http://HOST:PORT or openpi://HOST:PORT (or 'compare')")
    q.add_argument("--policy", metavar="URL",
                   help="the submission, instead of SUBMISSION: http://HOST:PORT (a dexvla server) or "
                        "openpi://HOST:PORT (an openpi policy server, put behind a `dexvla serve --openpi-upstream` "
                        "child; see the --openpi-* flags)")
    q.add_argument("compare_with", nargs="*", metavar="MORE",
                   help="with 'compare': the two RESULTS (folders or results.json) to compare; else more checkpoint "
                        "folders to evaluate, each into OUT/<its folder name> (see above)")
    q.add_argument("--suite", default=d.suite, help=f"suite name (default: {d.suite}; see --list-suites)")
    q.add_argument("--list-suites", action="store_true", help="list the suites and exit")
    q.add_argument("--resume", action="store_true",
                   help="continue the evaluation in OUT (an error if OUT holds none; rerunning the same command "
                        "without it resumes as well)")
    q.add_argument("--scripted", metavar="JSON",
                   help="instead of SUBMISSION, serve a scripted policy (dexvla.serve.scripted.ScriptedSpec fields "
                        "as JSON) in a child process: checks the evaluator and the twin without a model")
    q.add_argument("--episodes", type=int, default=d.episodes, help="episodes per suite entry (default: the suite's)")
    q.add_argument("--seed", type=int, default=d.seed, help=f"seed of the first episode (default: {EVAL_SEED})")
    q.add_argument("--workers", type=int,
                   help=f"parallel twin processes (default: {d.workers}; with --gpus / --servers N: 2 per server, at "
                        f"most this machine's cores, at least N)")
    q.add_argument("--out", type=Path, help="results folder (default: eval/<suite>, the name's other characters as _)")
    q.add_argument("--scheme", default=d.scheme, choices=SCHEMES,
                   help=f"how chunks become actions (default: {d.scheme})")
    q.add_argument("--replan", type=int, help="sync: actions executed per chunk (default: the whole chunk)")
    q.add_argument("--step-timeout", type=float, default=d.step_timeout,
                   help=f"seconds one chunk may take (default: {d.step_timeout:g})")
    q.add_argument("--connect-timeout", type=float, default=d.connect_timeout,
                   help=f"seconds to wait for an unreachable server before an episode; a URL's server unreachable "
                        f"that long ends the evaluation, the episodes left not run (default: {d.connect_timeout:g})")
    q.add_argument("--max-steps", type=int, default=d.max_steps,
                   help="cap every episode at N steps (default: the task's horizon)")
    q.add_argument("--mean-action", action="store_true", help="checkpoint: score its mean-action baseline instead")
    q.add_argument("--device", default="auto",
                   help="checkpoint: device to serve it on, or to run it on with --in-process (default: auto)")
    q.add_argument("--dataset", default="", metavar="NAME",
                   help="checkpoint: of one trained on several datasets, the one to serve, by its name or robot "
                        "(default: the first; dexvla serve --dataset)")
    q.add_argument("--in-process", action="store_true",
                   help="checkpoint (or --scripted): load the policy in this process (verified as the served one "
                        "is) and ask it once per step for the chunks of every world that needs one, as one batch, "
                        "instead of serving it in a child process; the episodes run as batches of twins (--worlds)")
    q.add_argument("--controller", default=d.controller, choices=list(CONTROLLERS),
                   help="override the controller the policy's info names (default: the info's, else "
                        f"{DEFAULT_CONTROLLER}; chunks that are not absolute run on its absolute form)")
    q.add_argument("--token", default=os.environ.get("DEXVLA_TOKEN", ""), help="bearer token of the server")
    q.add_argument("--no-video", action="store_true", help="do not record episode videos")
    q.add_argument("--rrd", nargs="?", const="", metavar="DIR",
                   help="also write a rerun recording of every episode: DIR/<episode>.rrd (DIR default OUT/rrd) "
                        "(default: none)")
    q.add_argument("--render-mode", choices=RENDER_MODES,
                   help="render every camera of the twins as meshes, gaussian splats or both "
                        "(default: each camera's own mode)")
    _add_backend_args(q, "episodes (the policy gets every world's observation of a step at once)")
    _add_ray_args(q)
    g = q.add_argument_group("several policy servers", "a checkpoint (or --scripted) served by N `dexvla serve` "
                                                       "children at once, each on a port of its own; every twin "
                                                       "worker's next episode goes to the server with the fewest "
                                                       "episodes in flight; one that dies or hangs is restarted, as "
                                                       "a lone server is; records, results and resume are the same "
                                                       "(each record notes its server and gpu). Not with a URL "
                                                       "submission, --in-process, --ray (it puts a server on every "
                                                       "GPU itself), --worlds > 1 or --backend mjwarp")
    g.add_argument("--gpus", type=int, metavar="N",
                   help="N servers, server i seeing the i-th GPU of this machine alone (CUDA_VISIBLE_DEVICES: the "
                        "entries of this process's own, in order, else 0..N-1), so --device stays auto or cuda; an "
                        "error if the machine has fewer than N GPUs. Several checkpoints: each in turn on all N")
    g.add_argument("--servers", type=int, metavar="N",
                   help="N servers not pinned to a GPU (--device as given: e.g. cpu); --gpus N is this with the "
                        "pinning")
    o = q.add_argument_group("openpi://", "how the twin talks to an openpi policy server, over what its metadata and "
                                          "the suite declare (defaults: observation/image -> the twin's first view, "
                                          "observation/wrist_image -> its second, observation/state -> state, "
                                          "prompt -> prompt; the twin controller's action dims, absolute actions, "
                                          "224x224 images)")
    o.add_argument("--openpi-map", action="append", default=[], metavar="KEY=VIEW",
                   help="openpi observation KEY carries VIEW (a view of the twin), 'state' or 'prompt' (repeatable); "
                        "replaces the entry with that key or target")
    o.add_argument("--openpi-action-dim", type=int, metavar="N",
                   help="take the first N dims of each returned action")
    o.add_argument("--openpi-meaning", choices=("absolute", "delta", "relative", "command"),
                   help="what the returned actions are")
    o.add_argument("--openpi-gripper-dims", metavar="I,J", help="the action dims that are grippers ('' for none)")
    o.add_argument("--openpi-size", nargs=2, type=int, metavar=("W", "H"), help="render every view at W x H")
    q.set_defaults(func=_eval)

    from .assets.commands import add_commands as add_asset_commands
    from .calib.commands import add_commands as add_calibration_commands
    from .replay.commands import add_commands as add_replay_commands
    from .twin.commands import add_commands as add_twin_commands
    from .viewer.commands import add_commands as add_viewer_commands

    add_calibration_commands(sub)
    add_replay_commands(sub)
    add_viewer_commands(sub)
    add_asset_commands(sub)
    add_twin_commands(sub)
    return p


def _scene_path(name: str) -> Path:
    from .assets import REPO_ASSETS

    path = Path(name)
    if not path.suffix:
        path = REPO_ASSETS / "scenes" / f"{name}.toml"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such scene (names are files under {REPO_ASSETS / 'scenes'})")
    return path


def _size(wh: list[int]) -> ImageSize:
    """``--size W H`` as an ImageSize (a ValueError naming the flag)."""
    from dexvla.data.imagesize import ImageSize

    try:
        return ImageSize.from_wh(wh)
    except ValueError as e:
        raise ValueError(f"--size: {e}") from None


def _splat_import(args: argparse.Namespace) -> int:
    import numpy as np

    from .geometry import rotation_angle
    from .render.scan_import import import_scan
    from .scene.build import Scene
    from .scene.spec import load_scene

    scene = Scene(load_scene(_scene_path(args.scene)))
    r = import_scan(args.scan, scene, args.out, qpos=args.qpos, scale=args.scale, margin=args.margin,
                    say=lambda line: print(f"splat import: {line}", file=sys.stderr, flush=True),
                    min_coverage=args.min_coverage)
    g = r.registration
    print(f"registered {args.scan}: scale {g.scale:.5f}, rotation {np.degrees(rotation_angle(g.R)):.2f} deg, "
          f"translation {np.round(g.t, 4).tolist()} m, fitness {g.fitness:.3f}, rmse {g.rmse * 1000:.2f} mm")
    for name, n in sorted(r.counts.items(), key=lambda kv: -kv[1]):
        print(f"  {n:8d} gaussians -> {r.files[name]} ({name})")
    print(f"scene entries: {r.toml}")
    return 0


def _render(args: argparse.Namespace) -> int:
    import mujoco
    import numpy as np
    from PIL import Image

    from .render.twin import TwinRenderer
    from .scene.build import Scene
    from .scene.spec import load_scene

    path = _scene_path(args.scene)
    scene = Scene(load_scene(path))
    if args.camera is None and not scene.spec.cameras:
        raise KeyError(f"{path}: no cameras; name one with --camera (views: {', '.join(scene.robot.wrist_cameras)})")
    view = args.camera or scene.spec.cameras[0].name
    camera = scene.camera_name(view)  # a view name (wrist) or the model's (robot/wrist)
    size = _size(args.size) if args.size else scene.cameras[camera]
    data = mujoco.MjData(scene.model)
    scene.reset(data, np.random.default_rng(args.seed))
    renderer = TwinRenderer(scene, {camera: size}, args.mode, device=args.device)
    try:
        rgb = renderer.rgb(data, camera)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(rgb).save(args.out)
        print(f"{args.out}: {size} {renderer.modes[camera]} render of {view!r}"
              + (f" ({camera})" if camera != view else "")
              + (f" ({renderer.splat_count} splats)" if renderer.splat_count else ""))
        if args.depth:  # metres -> mm; nothing seen is 0 in every mode (TwinRenderer.depth), beyond 65.535 m 65535
            mm = np.clip(np.nan_to_num(renderer.depth(data, camera), nan=0.0, posinf=0.0) * 1000.0, 0, 65535)
            args.depth.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(mm.astype(np.uint16)).save(args.depth)
            print(f"{args.depth}: depth in millimetres (16-bit; 0 where nothing is seen)")
    finally:
        renderer.close()
    return 0


def _robots(args: argparse.Namespace) -> int:
    from .robots import get_robot, robot_names

    for name in robot_names():
        if not args.verbose:
            print(name)
            continue
        r = get_robot(name)
        print(f"{name}: {r.description}")
        print(f"  source  {r.source}")
        for a in r.arms:
            print(f"  arm {a.name}: {len(a.joints)} joints ({', '.join(a.joints)}), tool site {a.ee_site}, "
                  f"gripper {', '.join(a.gripper.actuators)}")
        print(f"  wrist views {', '.join(r.wrist_cameras) or '-'}")
    return 0


def _tasks(args: argparse.Namespace) -> int:
    from .tasks.base import get_task, task_ids

    for tid in task_ids():
        if not args.verbose:
            print(tid)
            continue
        t = get_task(tid)
        print(f"{tid}: {t.description}")
        print(f"  scene {t.scene}, robots {', '.join(t.robots)}, views {', '.join(t.views)}, "
              f"{t.horizon} steps at {t.control_hz:g} Hz" + (", needs memory" if t.needs_memory else ""))
        print(f"  prompts: {' | '.join(t.prompts)}")
        from .sim.support import mjwarp_support

        print(f"  mjwarp backend: {mjwarp_support(tid)}")
    return 0


def _add_backend_args(q: argparse.ArgumentParser, what: str) -> None:
    from .sim.options import BACKENDS, DEFAULT_BACKEND

    q.add_argument("--backend", choices=BACKENDS, default=DEFAULT_BACKEND,
                   help=f"physics: mujoco (MuJoCo C on the CPU) or mjwarp (MuJoCo Warp: --worlds twins stepped "
                        f"together on a GPU, or on Warp's CPU device) (default: {DEFAULT_BACKEND})")
    q.add_argument("--worlds", type=int, default=1,
                   help=f"{what} stepped together in one batch of twins (default: 1; with mjwarp on a GPU, "
                        f"hundreds to thousands)")
    q.add_argument("--sim-device", help="Warp device of the mjwarp backend: cuda, cuda:1 or cpu (default: cuda "
                                        "when Warp sees a GPU, else cpu)")
    q.add_argument("--cameras-on-device", action="store_true",
                   help="with mjwarp: render every world's views in one call on the simulation device (mesh cameras by "
                        "MuJoCo Warp's ray tracer, splat and hybrid ones by the splat rasterizer; cameras without "
                        "colour calibration or background photo), instead of world by world; copied to the host"
                        + (", except for an --in-process policy: it reads them on the device (a video's frames are "
                           "copied)" if what.startswith("episodes (the policy") else ""))


def _add_ray_args(q: argparse.ArgumentParser) -> None:
    q.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                   help="run every episode as a Ray task with a twin of its own across the nodes of the Ray cluster "
                        "at ADDRESS (its head's HOST:PORT, or auto), or without ADDRESS on a local Ray instance "
                        "started for the run; a worker or node lost mid-episode runs that episode again elsewhere "
                        "(not with --workers or --worlds; put it after the positional arguments)")
    q.add_argument("--ray-cpus", type=int, metavar="N",
                   help="with --ray and no ADDRESS: the local Ray instance's CPUs, i.e. episodes at a time "
                        "(default: this machine's cores)")


def _ray_refusal(args: argparse.Namespace) -> str | None:
    """The one-line error of --ray / --ray-cpus with what they cannot go with (None: they are fine)."""
    if args.ray is None:
        return "--ray-cpus goes with --ray" if args.ray_cpus is not None else None
    said = [f"--{k} {getattr(args, k)}" for k in ("workers", "worlds") if getattr(args, k) > 1]
    if said:
        return f"--ray runs every episode as a Ray task with a twin of its own: drop {' and '.join(said)}"
    if args.backend != "mujoco":
        return f"--ray runs one twin per task on MuJoCo C: drop --backend {args.backend}"
    if args.ray_cpus is not None and (args.ray or args.ray_cpus < 1):
        return ("--ray-cpus N (>= 1) sets the CPUs of the local Ray instance --ray starts without ADDRESS"
                + (f"; the cluster at {args.ray} has its own" if args.ray else ""))
    return None


def _collect(args: argparse.Namespace) -> int:
    from .collect import CollectConfig, collect
    from .tasks.action_noise import NoiseSpec

    if args.episodes < 1 or args.workers < 1:
        print("error: --episodes and --workers must be >= 1", file=sys.stderr)
        return 2
    if refusal := _ray_refusal(args):
        print(f"error: {refusal}", file=sys.stderr)
        return 2
    try:
        noise = NoiseSpec(args.action_noise, args.noise_steps)
    except ValueError as e:
        print(f"error: --action-noise / --noise-steps: {e}", file=sys.stderr)
        return 2
    cfg = CollectConfig(task=args.task, robot=args.robot, controller=args.controller, episodes=args.episodes,
                        seed=args.seed, image_size=_size(args.size) if args.size else None,
                        record_sim=not args.no_sim, scene=args.scene, render_mode=args.render_mode,
                        backend=args.backend, worlds=args.worlds, device=args.sim_device,
                        cameras_on_device=args.cameras_on_device, noise=noise)
    rrd = None if args.rrd is None else (Path(args.rrd) if args.rrd else args.out / "rrd")
    rep = collect(cfg, args.out, workers=args.workers, progress=True, rrd=rrd,  # a bar on a terminal, else log lines
                  ray=args.ray, ray_cpus=args.ray_cpus)
    rate = rep.attempted / rep.seconds * 60 if rep.seconds > 0 else 0.0
    retried = f", {rep.infra_retries} re-run after a lost Ray worker" if rep.infra_retries else ""
    print(f"{args.out}: {rep.succeeded} episodes written, {rep.failed} failed (dropped), {rep.skipped} already done; "
          f"{rep.seconds:.1f} s ({rate:.1f} episodes/min){retried}")
    for f in rep.failures:
        print(f"  failed: episode {f['index']} (seed {f['seed']}): {f.get('reason', '')}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from .eval import EvalConfig, compare, load_results
    from .eval.runner import META_FILE, pool_refusal, pool_workers
    from .eval.submission import gpu_ids
    from .eval.suites import SUITES

    if args.list_suites:
        for name, suite in SUITES.items():
            n = sum(e.episodes for e in suite.entries)
            print(f"{name}: {suite.description} ({n} episodes: "
                  f"{', '.join(f'{e.task} x{e.episodes}' for e in suite.entries)})")
        print("task:<task>[/<robot>][,...]: those tasks alone, with the robot named or the task's first (20 episodes "
              "each; `dostwins tasks` lists them)")
        print("metaworld:mt10, metaworld:<task>[,<task>...]: MetaWorld's MT10 tasks, or any of its 50, in its own "
              "environment and process (20 episodes each)")
        return 0
    if args.policy is not None:
        if args.submission is not None and args.submission != "compare":
            print("error: --policy is the submission: drop SUBMISSION", file=sys.stderr)
            return 2
        args.submission = args.submission or args.policy
    if args.submission is None and args.scripted is None:
        print("error: give a SUBMISSION (checkpoint folder, http:// or openpi:// URL), or --list-suites",
              file=sys.stderr)
        return 2
    openpi = args.submission is not None and args.submission.startswith("openpi://")
    said = [f"--{k.replace('_', '-')}" for k in ("openpi_map", "openpi_action_dim", "openpi_meaning",
                                                 "openpi_gripper_dims", "openpi_size")
            if getattr(args, k) not in (None, [])]
    if said and not openpi:
        print(f"error: {', '.join(said)} go with an openpi:// submission", file=sys.stderr)
        return 2
    if args.submission is not None and args.scripted is not None:
        print("error: --scripted serves its own policy: drop SUBMISSION", file=sys.stderr)
        return 2
    if args.submission == "compare":
        if len(args.compare_with) != 2:
            print("error: eval compare takes two results (folders or results.json)", file=sys.stderr)
            return 2
        a, b = (load_results(Path(p)) for p in args.compare_with)
        print(compare(a, b, tuple(Path(p).name for p in args.compare_with)))
        return 0
    url = args.submission is not None and (openpi or args.submission.startswith(("http://", "https://")))
    checkpoints = [args.submission, *args.compare_with]
    if args.compare_with and (policy := next((c for c in checkpoints if c.startswith(("http://", "https://",
                                                                                       "openpi://"))), None)):
        print(f"error: several submissions are checkpoint folders, evaluated one after another: {policy} is a "
              f"policy server (evaluate it on its own)", file=sys.stderr)
        return 2
    if args.in_process and args.scripted is None and url:
        print("error: --in-process loads a checkpoint folder (or --scripted) in this process, not a policy server's "
              "URL", file=sys.stderr)
        return 2
    if args.dataset and (url or args.scripted is not None):
        print("error: --dataset picks a dataset of a checkpoint folder; a policy server's URL or --scripted serves "
              "what it serves", file=sys.stderr)
        return 2
    if refusal := _servers_refusal(args, url):
        print(f"error: {refusal}", file=sys.stderr)
        return 2
    n = args.gpus or args.servers or 1
    pooled = args.gpus is not None or args.servers is not None
    if args.workers is None:
        args.workers = pool_workers(n) if pooled else EvalConfig.workers
    if pooled and (refusal := pool_refusal(n, workers=args.workers, worlds=args.worlds, backend=args.backend,
                                           ray=args.ray is not None, names=_pool_flags(args))):
        print(f"error: {refusal}", file=sys.stderr)
        return 2
    if refusal := _ray_refusal(args):
        print(f"error: {refusal}", file=sys.stderr)
        return 2
    gpus = None
    if args.gpus is not None:
        try:
            gpus = gpu_ids(args.gpus)
        except ValueError as e:
            print(f"error: --gpus {args.gpus}: {e}", file=sys.stderr)
            return 2
    out = args.out or Path("eval") / re.sub(r"[^\w.-]+", "_", args.suite)  # task:pick_cube/ur5e -> task_pick_cube_ur5e
    if len(checkpoints) == 1:
        targets = [(args.submission, out)]
    else:
        names = [Path(c).resolve().name for c in checkpoints]
        if len(set(names)) < len(names):
            twice = next(c for c, name in zip(checkpoints, names, strict=True) if names.count(name) > 1)
            print(f"error: {twice}: another checkpoint of the command has its folder name, {Path(twice).name!r}, "
                  f"which names its results folder under {out}: give the checkpoints distinct folder names",
                  file=sys.stderr)
            return 2
        for c in checkpoints:
            if not (Path(c) / "exp.json").exists():
                print(f"error: {c}: not a checkpoint folder (no exp.json)", file=sys.stderr)
                return 2
        targets = [(c, out / name) for c, name in zip(checkpoints, names, strict=True)]
    for _c, folder in targets:
        if args.resume and not (folder / META_FILE).exists():
            print(f"error: {folder}: no evaluation to resume (no {META_FILE})", file=sys.stderr)
            return 2
    rrd = None if args.rrd is None else Path(args.rrd) if args.rrd else None
    cfg = EvalConfig(suite=args.suite, episodes=args.episodes, seed=args.seed, workers=args.workers,
                     scheme=args.scheme, replan=args.replan, step_timeout=args.step_timeout,
                     connect_timeout=args.connect_timeout, video=not args.no_video, controller=args.controller,
                     max_steps=args.max_steps, token=args.token, render_mode=args.render_mode,
                     backend=args.backend, worlds=args.worlds, sim_device=args.sim_device,
                     cameras_on_device=args.cameras_on_device, ray=args.ray, ray_cpus=args.ray_cpus)
    if len(targets) == 1:
        cfg.rrd = None if args.rrd is None else str(rrd or out / "rrd")
        return _eval_one(args, args.submission, out, cfg, n if pooled else 0, gpus)
    from dataclasses import replace

    from .eval.submission import ServerStartError

    codes = []
    for c, folder in targets:
        print(f"{c}: evaluating into {folder}", file=sys.stderr)
        run = replace(cfg, rrd=None if args.rrd is None else str(rrd / folder.name if rrd else folder / "rrd"))
        try:
            codes.append(_eval_one(args, c, folder, run, n if pooled else 0, gpus))
        except (ServerStartError, ValueError, FileNotFoundError, ConnectionError) as e:
            print(f"error: {c}: {e}", file=sys.stderr)  # bad input, as main() says it; the next checkpoint runs
            codes.append(2)
    return 2 if 2 in codes else max(codes)


def _servers_refusal(args: argparse.Namespace, url: bool) -> str | None:
    """The one-line error of --gpus / --servers with what they cannot go with (None: they are fine)."""
    said = [f"--{k} {getattr(args, k)}" for k in ("gpus", "servers") if getattr(args, k) is not None]
    if not said:
        return None
    if len(said) == 2:
        return f"--gpus N starts N servers, each on its GPU: drop --servers {args.servers}"
    flag = said[0]
    if (args.gpus or args.servers) < 1:
        return f"{flag}: the number of policy servers is at least 1"
    if url:
        return f"{flag} starts policy servers of a checkpoint folder (or --scripted), not of a running server's URL"
    if args.in_process:
        return f"--in-process runs the policy in this process, not in policy servers: drop {flag}"
    if args.gpus is not None and args.device not in ("auto", "cuda", "cuda:0"):
        return f"--gpus pins each server to one GPU, which it sees as cuda: --device {args.device} (use auto or cuda)"
    return None  # what the pool's episodes run in (--workers, --worlds, --backend, --ray): runner.pool_refusal


def _pool_flags(args: argparse.Namespace) -> dict[str, str]:
    """runner.pool_refusal's names as eval's flags (the pool: the --gpus or --servers given)."""
    pool = f"--gpus {args.gpus}" if args.gpus is not None else f"--servers {args.servers}"
    return {"pool": pool, "workers": "--workers", "worlds": "--worlds", "backend": "--backend", "ray": "--ray"}


def _eval_one(args: argparse.Namespace, submission_arg: str | None, out: Path, cfg: EvalConfig, servers: int,
              gpus: list[str] | None) -> int:
    """``dostwins eval`` of one submission (``args.scripted`` when ``submission_arg`` is None) into ``out``, on
    ``servers`` policy servers (0: the one, unpooled; ``gpus``: pinned); its exit status."""
    from .eval import ServerProcess, evaluate, for_checkpoint, success_table
    from .eval.results import not_run_line
    from .eval.submission import checkpoint_args, checkpoint_identity, in_process, serve_pool
    from .folders import output_folder

    openpi = submission_arg is not None and submission_arg.startswith("openpi://")
    with output_folder(out):  # a run that fails before writing anything leaves no empty folder behind
        if args.scripted is not None and args.in_process:
            server = submission = in_process(["--scripted", args.scripted])
        elif args.scripted is not None and servers:
            server = submission = serve_pool(["--scripted", args.scripted], servers, gpus, log_dir=out)
        elif args.scripted is not None:
            server = submission = ServerProcess(["--scripted", args.scripted], log_path=out / "server.log")
        elif submission_arg.startswith(("http://", "https://")):
            submission = submission_arg
            server = None
        elif openpi:
            from .eval.openpi_policy import OpenpiSubmission, declaration_from_args

            declared = declaration_from_args(args.openpi_map, args.openpi_action_dim, args.openpi_meaning,
                                             args.openpi_gripper_dims, args.openpi_size)
            server = submission = OpenpiSubmission(submission_arg, args.suite, declared, controller=args.controller,
                                                   render_mode=args.render_mode, api_key=args.token,
                                                   log_path=out / "server.log")
        elif args.in_process:
            server = submission = in_process(
                checkpoint_args(submission_arg, args.mean_action, args.device, args.dataset),
                checkpoint_identity(submission_arg, args.mean_action, args.dataset))
        elif servers:
            server = submission = serve_pool(
                checkpoint_args(submission_arg, args.mean_action, args.device, args.dataset), servers, gpus,
                checkpoint_identity(submission_arg, args.mean_action, args.dataset), log_dir=out)
        else:
            server = submission = for_checkpoint(submission_arg, mean_action=args.mean_action, device=args.device,
                                                 log_path=out / "server.log", dataset=args.dataset)
        try:
            results = evaluate(submission, out, cfg, progress=True)  # a bar on a terminal, else log lines
        finally:
            if server is not None:
                server.stop()
    print(success_table(results, f"{args.suite}: {results['meta'].get('policy', '')}"))
    print(f"wrote {out / 'results.json'} and {out / 'report.html'}")
    line = not_run_line(results)
    if line:
        print(line, file=sys.stderr)
        return EXIT_NOT_RUN
    return 0


def main(argv: list[str] | None = None) -> int:
    from dexvla.data.errors import DexdataError

    from .assets import AssetError
    from .eval.submission import ServerStartError
    from .scene.spec import SceneError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (DexdataError, AssetError, SceneError, ServerStartError, KeyError, ValueError, FileNotFoundError,
            ConnectionError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug, not bad input
        if os.environ.get("DOSTWINS_DEBUG"):
            raise
        print(f"error: unexpected {type(e).__name__}: {e} (a bug: please report it; DOSTWINS_DEBUG=1 shows the "
              f"traceback)", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
