"""``dexvla data ...``: inspect, check, summarise, convert, export and generate Dexdata datasets."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from .errors import DexdataError
from .imagesize import ImageSize
from .meaning import ACTION_MEANINGS, DEFAULT_MEANING
from .meta import RGB_CODECS, VideoSettings
from ..config import AUTO_MODE
from .transforms import ACTION_MODES, NORM_METHODS


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="Dexdata datasets: info, init, validate, stats, convert, export, generate, demo",
                       description="Work with Dexdata datasets (mp4 per camera per episode + one jsonl line "
                                   "per frame).")
    dsub = p.add_subparsers(dest="data_cmd", metavar="COMMAND", required=True)

    q = dsub.add_parser("info", help="episodes, frames, cameras, resolutions, dims, duration, size on disk")
    q.add_argument("dataset", type=Path)
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    q.set_defaults(func=_info)

    q = dsub.add_parser("init", help="write meta.json for a dataset written by another tool (checked against it)",
                        description="Write DIR/meta.json (its schema: `dexvla data schema`). Where DIR holds "
                                    "episodes already, every value given is checked against the first one, and "
                                    "camera sizes and dims not given are read from it.")
    q.add_argument("dataset", type=Path)
    q.add_argument("--fps", type=float, required=True, help="frames (control steps) per second")
    q.add_argument("--camera", action="append", default=[], metavar="NAME[:WxH]",
                   help="a camera, in the order of its images_N key (repeat; e.g. --camera front:640x480 --camera "
                        "wrist): width x height as `dexvla data info` prints it; the size may be left out where "
                        "its videos exist")
    q.add_argument("--state-names", type=_names, help="comma-separated name of each state value")
    q.add_argument("--action-names", type=_names, help="comma-separated name of each action value")
    q.add_argument("--state-dim", type=int, help="values in the state (default: the names', else the data's)")
    q.add_argument("--action-dim", type=int, help="values in an action (default: the names', else the data's)")
    q.add_argument("--action-meaning", choices=ACTION_MEANINGS, default=DEFAULT_MEANING,
                   help="what the stored actions are: absolute targets in the state's space (poses, joint "
                        "positions; the default), per-step delta changes of the state, offsets relative to the "
                        "frame's state, or commands in their own space (velocities, torques)")
    q.add_argument("--robot", help="the robot that recorded it")
    q.add_argument("--non-delta-dims", type=_dims, default=[], metavar="I,J",
                   help="action dims kept absolute when actions are differenced (grippers)")
    q.add_argument("--periodic-dims", type=_dims, default=[], metavar="I,J",
                   help="angle dims whose differences wrap")
    q.add_argument("--force", action="store_true", help="replace an existing meta.json")
    q.set_defaults(func=_init)

    q = dsub.add_parser("schema", help="print the JSON Schema of meta.json (or its path with --path)")
    q.add_argument("--path", action="store_true", help="print where the schema file is instead")
    q.set_defaults(func=_schema)

    q = dsub.add_parser("validate", help="check every line and every referenced file; changes nothing",
                        description="Check every jsonl line and every referenced video/image. Prints one "
                                    "'path:line: message' per problem and exits 1 if there is any.")
    q.add_argument("dataset", type=Path)
    q.add_argument("--deep", action="store_true", help="decode every frame of every video (slow)")
    q.add_argument("--no-warnings", action="store_true", help="do not print warnings")
    q.set_defaults(func=_validate)

    q = dsub.add_parser("stats", help="write norm_stats.json (min, max, mean, std, q01, q99 of state and action)",
                        description="Streaming statistics of state and of actions as the model sees them "
                                    "(chunked to --horizon steps, after the --action-mode transform).")
    q.add_argument("dataset", type=Path)
    q.add_argument("--out", type=Path, help="output file (default: DATASET/norm_stats.json)")
    q.add_argument("--action-mode", choices=(AUTO_MODE, *ACTION_MODES), default=AUTO_MODE,
                   help="model targets: the actions as they are (absolute), per-step deltas, or relative to the "
                        "current state; auto (the default) is what meta.json's action_meaning calls for: delta for "
                        "absolute targets, absolute for delta, relative and command actions (an Exp's "
                        "action.mode=auto does the same)")
    q.add_argument("--horizon", type=int, default=16,
                   help="action chunk length: the model.horizon of the Exp that trains on it (default: 16; the "
                        "OFT examples train 8)")
    q.add_argument("--method", choices=NORM_METHODS, default="quantile",
                   help="normalization the statistics are meant for (recorded in the file; default: quantile)")
    q.add_argument("--max-frames", type=int, default=5_000_000,
                   help="above this many frames, use whole episodes drawn with --seed (default: 5000000)")
    q.add_argument("--seed", type=int, default=0)
    q.set_defaults(func=_stats)

    q = dsub.add_parser(
        "convert", help="convert a LeRobot (v3.0) or an RLDS (Open-X TFRecord) dataset to Dexdata",
        description="Convert a dataset to Dexdata. --from lerobot (the default): a LeRobot dataset (v3.0 layout); "
                    "video segments are copied without re-encoding where they start on a keyframe. --from rlds: "
                    "an RLDS dataset as TensorFlow Datasets writes it (Open-X: features.json, dataset_info.json and "
                    "<name>-<split>.tfrecord-NNNNN-of-NNNNN shards; SOURCE is the version folder or the folder "
                    "above it), read without TensorFlow, both CRCs of every record checked; its JPEG/PNG images "
                    "are encoded into videos. RLDS keys are paths under steps/ (then steps/observation/, then the "
                    "episode level), e.g. observation/image, action.")
    q.add_argument("source", type=Path)
    q.add_argument("dest", type=Path)
    q.add_argument("--from", dest="fmt", choices=["lerobot", "rlds"], default="lerobot", help="source format")
    q.add_argument("--episodes", help="comma-separated episode indices (default: all; rlds: in shard order)")
    r = q.add_argument_group("RLDS (--from rlds)")
    r.add_argument("--camera", action="append", metavar="SRC[=NAME]",
                   help="an image feature to record as camera NAME (repeat; default: every 8-bit image among the "
                        "steps, named by its last key), e.g. --camera image=front --camera wrist_image=wrist")
    r.add_argument("--state", type=_names, metavar="KEY[,KEY...]",
                   help="the state's features, concatenated in order (default: observation/state)")
    r.add_argument("--action", type=_names, metavar="KEY[,KEY...]",
                   help="the action's features, concatenated in order (default: action)")
    r.add_argument("--prompt-key", metavar="KEY",
                   help="the text feature used as the prompt (default: language_instruction, else "
                        "observation/natural_language_instruction; none found: empty prompts)")
    r.add_argument("--fps", type=float, help="frames per second (RLDS records none; default: 10)")
    r.add_argument("--split", help="the split to convert (default: train)")
    _video_args(q)
    q.set_defaults(func=_convert)

    q = dsub.add_parser(
        "export", help="write a Dexdata dataset as a LeRobot (v3.0) dataset",
        description="Write the Dexdata dataset DATASET as a LeRobot dataset (v3.0 layout) in DEST, a new or empty "
                    "folder, for LeRobot's own LeRobotDataset: data/chunk-000/file-000.parquet (state, action, "
                    "extra keys, timestamps, indices), one mp4 per camera with the episodes back to back "
                    "(videos/observation.images.<camera>/...), meta/info.json, stats.json, tasks.parquet and "
                    "episodes/ (each episode's video segment). Every camera's episode video is copied packet by "
                    "packet where it can be (one video holding the episode's frames in order); the others are "
                    "re-encoded, and the report printed at the end names each and why. Depth views, extra keys "
                    "LeRobot cannot hold and per-episode records are left out (also listed). `dexvla data "
                    "convert DEST DIR` reads it back.")
    q.add_argument("dataset", type=Path, help="the Dexdata dataset")
    q.add_argument("dest", type=Path, help="where the LeRobot dataset goes (a new or empty folder)")
    _video_args(q, inherit=True)
    q.set_defaults(func=_export)

    q = dsub.add_parser("generate", help="write procedural pick-and-place episodes (for trying things out)")
    q.add_argument("dest", type=Path)
    _gen_args(q)
    _video_args(q)
    q.set_defaults(func=_generate)

    q = dsub.add_parser("demo", help="generate a dataset, then validate, summarise, compute stats and load it",
                        description="End-to-end tour of the data layer on a dataset it generates.")
    q.add_argument("--out", type=Path, default=Path("out/demo"), help="folder for the demo dataset")
    _gen_args(q, episodes=12, length=80)
    q.add_argument("--workers", type=int, default=2, help="DataLoader workers (default: 2)")
    q.set_defaults(func=_demo)


def _video_args(q: argparse.ArgumentParser, inherit: bool = False) -> None:
    """--codec, --crf, --gop; with ``inherit`` they apply to re-encoded videos and default to the dataset's own."""
    d = VideoSettings()
    what = " of re-encoded videos" if inherit else ""
    own = "the dataset's own"
    q.add_argument("--codec", choices=RGB_CODECS, default=None if inherit else d.codec,
                   help=f"video codec{what} (default: {own if inherit else d.codec})")
    q.add_argument("--crf", type=int, default=None if inherit else d.crf,
                   help=f"quality{what}, lower is better (default: {own if inherit else d.crf})")
    q.add_argument("--gop", type=int, default=None if inherit else d.gop,
                   help=f"keyframe interval{what} in frames (default: {own if inherit else d.gop})")


def _gen_args(q: argparse.ArgumentParser, episodes: int = 8, length: int = 60) -> None:
    q.add_argument("--episodes", type=int, default=episodes, help=f"episodes (default: {episodes})")
    q.add_argument("--length", type=int, default=length, help=f"frames per episode (default: {length})")
    q.add_argument("--size", type=int, nargs=2, default=[224, 224], metavar=("W", "H"),
                   help="image width and height in pixels, as everywhere: --size 640 480 is 640x480 (default: 224 224)")
    q.add_argument("--depth", action="store_true", help="also record a depth view of cam_high")
    q.add_argument("--seed", type=int, default=0)


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(f"expected comma-separated names, got {text!r}")
    return names


def _dims(text: str) -> list[int]:
    try:
        return [int(d) for d in text.split(",") if d.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated dims (integers), got {text!r}") from None


def _init(args: argparse.Namespace) -> int:
    from .init_meta import init_meta, parse_camera

    meta = init_meta(args.dataset, args.fps, [parse_camera(c) for c in args.camera], state_names=args.state_names,
                     action_names=args.action_names, state_dim=args.state_dim, action_dim=args.action_dim,
                     action_meaning=args.action_meaning, robot=args.robot, non_delta_dims=args.non_delta_dims,
                     periodic_dims=args.periodic_dims, force=args.force)
    cams = ", ".join(f"{c.key} {c.name} {c.size}" for c in meta.cameras) or "no cameras"
    print(f"wrote {args.dataset / 'meta.json'}: {meta.fps:g} fps, {cams}, state {meta.state_dim} dims, action "
          f"{meta.action_dim} dims ({meta.action_meaning}); check it with `dexvla data validate {args.dataset}`")
    return 0


def _schema(args: argparse.Namespace) -> int:
    from .meta import SCHEMA_FILE

    print(SCHEMA_FILE if args.path else SCHEMA_FILE.read_text(encoding="utf-8"), end="\n" if args.path else "")
    return 0


def _size(args: argparse.Namespace) -> ImageSize:
    try:
        return ImageSize.from_wh(args.size)
    except ValueError as e:
        raise DexdataError("--size", str(e)) from None


def _settings(args: argparse.Namespace) -> VideoSettings:
    return VideoSettings(codec=args.codec, crf=args.crf, gop=args.gop)


def _info(args: argparse.Namespace) -> int:
    from .info import dataset_info, format_info

    info = dataset_info(args.dataset)
    print(json.dumps(info, indent=1) if args.json else format_info(info))
    return 0


def _validate(args: argparse.Namespace) -> int:
    from .validate import validate

    rep = validate(args.dataset, deep=args.deep, progress=sys.stderr.isatty())
    for p in rep.problems:
        print(p)
    if not args.no_warnings:
        for w in rep.warnings:
            print(f"{w.path}:{w.line}: warning: {w.message}")
    verdict = "OK" if rep.ok else f"{len(rep.problems)} problem(s)"
    print(f"{args.dataset}: {verdict} ({rep.episodes} episodes, {rep.frames} frames, {rep.videos} videos checked)",
          file=sys.stderr)
    return 0 if rep.ok else 1


def _stats(args: argparse.Namespace) -> int:
    from .reader import DexdataReader
    from .stats import NORM_STATS_FILE, compute_norm_stats

    if args.horizon < 1:
        raise DexdataError("--horizon", "must be >= 1")
    reader = DexdataReader(args.dataset)
    ns = compute_norm_stats(reader, action_mode=args.action_mode, horizon=args.horizon, method=args.method,
                            max_frames=args.max_frames, seed=args.seed, progress=sys.stderr.isatty())
    out = args.out or (args.dataset / NORM_STATS_FILE)
    ns.save(out)
    src = ns.source or {}
    print(f"wrote {out}: {ns.action_mode} actions over {ns.horizon} steps ({src.get('frames')} frames of "
          f"{src.get('episodes')} episodes" + (", sampled" if src.get("sampled") else "") + ")")
    return 0


RLDS_OPTIONS = ("camera", "state", "action", "prompt_key", "fps", "split")


def _convert(args: argparse.Namespace) -> int:
    try:
        eps = [int(x) for x in args.episodes.split(",")] if args.episodes else None
    except ValueError:
        raise DexdataError("--episodes", f"expected comma-separated episode indices, got {args.episodes!r}") from None
    if args.fmt == "rlds":
        return _convert_rlds(args, eps)
    given = [k for k in RLDS_OPTIONS if getattr(args, k) is not None]
    if given:
        opt = "--" + given[0].replace("_", "-")
        raise DexdataError(opt, "applies to --from rlds only")
    from .convert.lerobot import convert_lerobot

    rep = convert_lerobot(args.source, args.dest, video=_settings(args), episodes=eps, progress=sys.stderr.isatty())
    print(f"converted {rep.episodes} episodes ({rep.frames} frames) to {args.dest}: {rep.videos_copied} videos "
          f"copied as they were, {rep.videos_reencoded} re-encoded"
          + (f"; skipped {', '.join(rep.skipped_features)}" if rep.skipped_features else ""))
    return 0


def _camera_arg(text: str) -> tuple[str, str | None]:
    src, _, name = text.partition("=")
    if not src.strip() or (_ and not name.strip()):
        raise DexdataError("--camera", f"expected SRC or SRC=NAME, got {text!r}")
    return src.strip(), name.strip() or None


def _convert_rlds(args: argparse.Namespace, eps: list[int] | None) -> int:
    from .convert.rlds import DEFAULT_FPS, convert_rlds

    fps = args.fps if args.fps is not None else DEFAULT_FPS
    cams = [_camera_arg(c) for c in args.camera] if args.camera else None
    rep = convert_rlds(args.source, args.dest, fps=fps, cameras=cams, state=args.state, action=args.action,
                       prompt_key=args.prompt_key, split=args.split or "train", episodes=eps, video=_settings(args),
                       progress=sys.stderr.isatty())
    print(f"converted {rep.episodes} episodes ({rep.frames} frames) of {rep.name} ({rep.split}) to {args.dest} at "
          f"{fps:g} fps" + (" (RLDS records no frame rate: --fps sets it)" if args.fps is None else ""))
    print(f"  cameras: {', '.join(f'{k} <- {v}' for k, v in rep.cameras.items()) or 'none'}")
    print(f"  state <- {' + '.join(rep.state)}; action <- {' + '.join(rep.action)}; prompt <- {rep.prompt or 'none'}")
    if rep.extras:
        print(f"  extra keys: {', '.join(rep.extras)}")
    if rep.skipped:
        print(f"  skipped: {'; '.join(rep.skipped)}")
    return 0


def _export(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from .convert.lerobot_export import export_lerobot
    from .meta import read_meta

    video = None
    given = {k: getattr(args, k) for k in ("codec", "crf", "gop") if getattr(args, k) is not None}
    if given:
        meta = read_meta(args.dataset) if args.dataset.is_dir() else None
        video = replace(meta.video if meta is not None else VideoSettings(), **given)
    rep = export_lerobot(args.dataset, args.dest, video=video, progress=sys.stderr.isatty())
    print(f"exported {rep.episodes} episodes ({rep.frames} frames) to {args.dest}: {rep.videos_copied} videos copied "
          f"as they were, {rep.videos_reencoded} re-encoded")
    shown = 10
    for line in rep.reencoded[:shown]:
        print(f"  re-encoded {line}")
    if len(rep.reencoded) > shown:
        print(f"  ... and {len(rep.reencoded) - shown} more re-encoded")
    if rep.derived_actions:
        print(f"  actions: {rep.derived_actions} episodes store none; their next-state actions were written")
    if rep.skipped:
        print(f"  left out: {'; '.join(rep.skipped)}")
    return 0


def _generate(args: argparse.Namespace) -> int:
    from .synthetic import write_synthetic

    size = _size(args)
    write_synthetic(args.dest, episodes=args.episodes, length=args.length, seed=args.seed,
                    size=(size.height, size.width), depth=args.depth, video=_settings(args),
                    progress=sys.stderr.isatty())
    print(f"wrote {args.episodes} episodes of {args.length} frames to {args.dest}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from .info import dataset_info, format_info
    from .reader import DexdataReader
    from .stats import compute_norm_stats
    from .synthetic import write_synthetic
    from .torch_dataset import DexDataset, make_loader
    from .transforms import Chunk, DeltaActions, Normalize, PadDims, Pipeline
    from .validate import validate

    tty = sys.stderr.isatty()
    root = args.out
    if root.exists() and not root.is_dir():
        raise DexdataError(root, "exists and is not a folder; choose another --out")
    if root.exists() and any(root.iterdir()):
        meta_file = root / "meta.json"
        if not meta_file.exists() or "dexvla.data.synthetic" not in meta_file.read_text(encoding="utf-8"):
            raise DexdataError(root, "exists and is not a demo dataset; choose another --out")
        shutil.rmtree(root)
    size = _size(args)
    print(f"== 1. generate {args.episodes} episodes x {args.length} frames (2 views {size}"
          + (" + depth" if args.depth else "") + f") into {root}")
    t0 = time.perf_counter()
    write_synthetic(root, episodes=args.episodes, length=args.length, seed=args.seed, size=(size.height, size.width),
                    depth=args.depth, progress=tty)
    print(f"   {time.perf_counter() - t0:.1f} s")
    print("== 2. validate")
    rep = validate(root, progress=tty)
    for p in rep.problems:
        print("  ", p)
    print(f"   {'OK' if rep.ok else 'FAILED'}: {rep.episodes} episodes, {rep.frames} frames, {rep.videos} videos")
    if not rep.ok:
        return 1
    print("== 3. info")
    print("\n".join("   " + ln for ln in format_info(dataset_info(root)).splitlines()))
    print("== 4. norm stats (delta actions, horizon 16)")
    reader = DexdataReader(root)
    ns = compute_norm_stats(reader, action_mode="delta", horizon=16, progress=tty)
    ns.save(root / "norm_stats.json")
    a = ns.stats["action"]
    print(f"   wrote {root / 'norm_stats.json'}; action q01 {a.q01.round(3).tolist()}")
    print(f"   action q99 {a.q99.round(3).tolist()}")
    print(f"== 5. load training batches ({args.workers} workers, chunk 16, quantile-normalized, padded to 16 dims)")
    m = reader.meta
    pipe = Pipeline([Chunk(16), DeltaActions("delta", m.non_delta_dims, m.periodic_dims, m.periodic_range),
                     Normalize(ns.stats), PadDims(16)])
    ds = DexDataset(reader, pipe)
    loader = make_loader(ds, batch_size=16, num_workers=args.workers)
    t0 = time.perf_counter()
    n = 0
    batch = None
    for batch in loader:
        n += len(batch["prompt"])
    dt = time.perf_counter() - t0
    assert batch is not None
    shapes = {k: tuple(v.shape) for k, v in batch["images"].items()}
    print(f"   {n} samples in {dt:.2f} s ({n / dt:.0f} samples/s, worker start-up included)")
    print(f"   batch: images {shapes} uint8, state {tuple(batch['state'].shape)}, actions "
          f"{tuple(batch['actions'].shape)}, action_dim_mask {batch['action_dim_mask'][0].int().tolist()}")
    ep, t = int(batch["episode"][0]), int(batch["frame"][0])
    table = reader.table(ep)
    inv = pipe.inverse({"actions": batch["actions"][0].numpy(), "state": table.state[t],
                        "action_dim_mask": batch["action_dim_mask"][0].numpy()})["actions"]
    truth = table.action[t: t + 16]
    err = float(abs(inv[: len(truth)] - truth).max())
    print(f"   inverse pipeline: chunk -> {inv.shape[1]}-dim absolute actions, max error {err:.1e} vs the dataset")
    print(f"done: {root}")
    return 0
