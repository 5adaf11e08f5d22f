"""The ``dostwins`` command: robots, tasks, data collection."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from . import __version__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dostwins",
                                description="DOS-Twins: Real2Sim digital twins for evaluating robot policies.")
    p.add_argument("--version", action="version", version=f"dostwins {__version__}")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND", required=True)

    q = sub.add_parser("robots", help="list the robot registry (one name per line; -v for details)")
    q.add_argument("-v", "--verbose", action="store_true")
    q.set_defaults(func=_robots)

    q = sub.add_parser("tasks", help="list the task registry (one id per line; -v for details)")
    q.add_argument("-v", "--verbose", action="store_true")
    q.set_defaults(func=_tasks)

    q = sub.add_parser("collect", help="record scripted-expert demonstrations of a task as a Dexdata dataset",
                       description="Run the task's scripted expert and write the successful episodes to a Dexdata "
                                   "dataset. Episode i uses seed SEED+i; re-running the command skips episodes "
                                   "already attempted (see OUT/collect_log.jsonl); failed episodes are counted, "
                                   "not written.")
    q.add_argument("--task", required=True, help="task id (see `dostwins tasks`)")
    q.add_argument("--robot", help="robot name (default: the task's first robot)")
    q.add_argument("--controller", default="ee_delta", choices=["ee_delta", "ee_abs", "joint"],
                   help="action space recorded (default: ee_delta)")
    q.add_argument("--episodes", type=int, default=10, help="episodes to attempt (default: 10)")
    q.add_argument("--seed", type=int, default=0, help="seed of episode 0 (default: 0)")
    q.add_argument("--out", type=Path, required=True, help="dataset folder (created or resumed)")
    q.add_argument("--workers", type=int, default=1, help="parallel worker processes (default: 1)")
    q.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="image size (default: the scene's)")
    q.add_argument("--no-sim", action="store_true", help="do not record the per-frame simulator state")
    q.set_defaults(func=_collect)
    return p


def _robots(args) -> int:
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


def _tasks(args) -> int:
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
    return 0


def _collect(args) -> int:
    from .collect import CollectConfig, collect

    if args.episodes < 1 or args.workers < 1:
        print("error: --episodes and --workers must be >= 1", file=sys.stderr)
        return 2
    cfg = CollectConfig(task=args.task, robot=args.robot, controller=args.controller, episodes=args.episodes,
                        seed=args.seed, image_size=tuple(args.size) if args.size else None,
                        record_sim=not args.no_sim)
    rep = collect(cfg, args.out, workers=args.workers, progress=sys.stderr.isatty())
    rate = rep.attempted / rep.seconds * 60 if rep.seconds > 0 else 0.0
    print(f"{args.out}: {rep.succeeded} episodes written, {rep.failed} failed (dropped), {rep.skipped} already done; "
          f"{rep.seconds:.1f} s ({rate:.1f} episodes/min)")
    for f in rep.failures:
        print(f"  failed: episode {f['index']} (seed {f['seed']}): {f.get('reason', '')}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from dexvla.data.errors import DexdataError

    from .assets import AssetError
    from .scene.spec import SceneError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (DexdataError, AssetError, SceneError, KeyError, ValueError) as e:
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
