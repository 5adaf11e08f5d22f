"""``dostwins view TARGET``: the browser viewer (viser). TARGET is a scene (name under assets/scenes/ or a
.toml file), an episode .jsonl, a Dexdata dataset folder, an evaluation folder or a replay folder; a scene
opens for teleoperation, or with ``--policy`` in live mode. Prints the URL and serves until Ctrl-C."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .app import DEFAULT_HOST, DEFAULT_PORT


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="watch a scene, an episode, a dataset, an evaluation or a replay in the browser",
                       description=__doc__)
    p.add_argument("target", metavar="TARGET",
                   help="a scene name or .toml file, an episode .jsonl, a Dexdata dataset folder, an evaluation "
                        "folder (dostwins eval --out) or a replay folder (dostwins replay --out)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"port to serve on; 0 picks a free one (default: {DEFAULT_PORT})")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"address to bind; 0.0.0.0 lets other machines connect (default: {DEFAULT_HOST})")
    p.add_argument("--policy", metavar="URL|CHECKPOINT",
                   help="live mode on a scene: a policy server URL or a checkpoint folder to serve (default: none, "
                        "teleoperation)")
    p.add_argument("--record", metavar="DIR", type=Path,
                   help="teleoperation: the Dexdata dataset recorded episodes go to (default: teleop/<scene>)")
    p.add_argument("--seed", type=int, default=0, help="live mode and teleoperation: the first reset's seed "
                                                       "(default: 0)")
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"),
                   help="teleoperation: every camera view's size (default: each camera's own)")
    p.add_argument("--no-splats", action="store_true",
                   help="do not draw the scene's scanned gaussian splats (default: drawn)")
    p.set_defaults(func=_view)


def _view(args: argparse.Namespace) -> int:
    from ..cli import _size
    from .app import ViewerOptions, open_viewer

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port {args.port}: not a port number (0..65535)")
    opts = ViewerOptions(host=args.host, port=args.port, policy=args.policy, record=args.record, seed=args.seed,
                         splats=not args.no_splats, size=_size(args.size) if args.size else None)
    viewer = open_viewer(args.target, opts)
    try:
        print(f"viewing {viewer.target} at {viewer.url} (Ctrl-C stops)", flush=True)
        while True:
            time.sleep(3600)
    finally:
        viewer.close()
