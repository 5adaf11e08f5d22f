"""Write small datasets in LeRobot's v3.0 on-disk layout (for the converter's tests and benchmarks).

The layout is the one LeRobot 0.4.x writes::

    meta/info.json                              codebase_version "v3.0", fps, features, path templates
    meta/stats.json                             per-feature min/max/mean/std/count/q01..q99
    meta/tasks.parquet                          task_index int64, the task string as the pandas index
    meta/episodes/chunk-000/file-000.parquet    one row per episode: length, data file, video segments, stats
    data/chunk-000/file-NNN.parquet             one row per frame (no video columns)
    videos/<key>/chunk-000/file-NNN.mp4         all episodes of one camera (per file) back to back

Only pyarrow, numpy and PyAV are used (no pandas, no PIL, no LeRobot). Each camera's episodes are
encoded back to back by one :class:`dexvla.data.video.VideoEncoder` (AV1 by default, keyframe every
``gop`` frames, like LeRobot's ``g=2``), so an episode starts on a keyframe exactly when its first frame
index inside the file is a multiple of ``gop``. With ``image_storage="image"`` the cameras are
``dtype: image`` features whose frames are PNG bytes in the data parquet (``{bytes, path}`` structs).

    ds = write_lerobot_v3(tmp_path / "src", n_episodes=3, lengths=[12, 16, 10], size=(32, 48))
    ds.episodes[1][3]["state"]          # what was written, for comparisons
    ds.video_path("observation.images.cam_high")
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Sequence

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dexvla.data.meta import VideoSettings
from dexvla.data.synthetic import STATE_NAMES, synthetic_episode
from dexvla.data.video import VideoEncoder, probe

IMAGE_PREFIX = "observation.images."
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
CHUNKS_SIZE = 1000
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
FRAME_KEYS = ("images", "depths", "state", "action", "task", "prompt")  # everything else is an extra feature
CODEC_NAMES = {"av1": "av1", "h264": "h264", "h264-lossless": "h264", "hevc": "hevc"}


@dataclass
class LeRobotV3Dataset:
    """What :func:`write_lerobot_v3` wrote, to compare a conversion against."""

    root: Path
    fps: float
    episodes: list[list[dict[str, Any]]]  # the frames as written (images, state, action, task, extras)
    tasks: list[str]  # by task_index
    camera_keys: list[str]  # feature keys, e.g. "observation.images.cam_high"
    features: dict[str, dict[str, Any]]
    image_storage: str
    episodes_per_file: int
    gop: int
    encode_per_episode: bool = False
    starts: list[int] = field(default_factory=list)  # global index of each episode's first frame

    @property
    def lengths(self) -> list[int]:
        return [len(e) for e in self.episodes]

    def file_index(self, episode: int) -> int:
        return episode // self.episodes_per_file

    def data_path(self, file_index: int = 0) -> Path:
        return self.root / DATA_PATH.format(chunk_index=0, file_index=file_index)

    def video_path(self, key: str, file_index: int = 0) -> Path:
        return self.root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=file_index)

    def segment(self, episode: int) -> tuple[int, int]:
        """[first, last + 1) frame of ``episode`` inside its video file."""
        f = self.file_index(episode)
        first = sum(self.lengths[f * self.episodes_per_file: episode])
        return first, first + self.lengths[episode]

    def starts_on_keyframe(self, episode: int) -> bool:
        return self.encode_per_episode or self.segment(episode)[0] % self.gop == 0


def synthetic_frames(n_episodes: int = 3, lengths: int | Sequence[int] = 12, seed: int = 0,
                     size: tuple[int, int] = (32, 48), tasks: Sequence[str] | None = None) -> list[list[dict]]:
    """Procedural episodes (``dexvla.data.synthetic``) as frame dicts: images {"cam_high", "cam_wrist"},
    state float32[7], action float32[7] (the next state plus a small offset), task (the synthetic prompt
    unless ``tasks`` gives one per episode)."""
    lengths = [lengths] * n_episodes if isinstance(lengths, int) else list(lengths)
    if len(lengths) != n_episodes:
        raise ValueError(f"{len(lengths)} lengths for {n_episodes} episodes")
    out = []
    for e, n in enumerate(lengths):
        rng = np.random.default_rng([seed, e])
        frames = list(synthetic_episode(rng, n, size))
        for t, fr in enumerate(frames):
            nxt = frames[min(t + 1, n - 1)]["state"]
            fr["action"] = (nxt + np.float32(0.001) * np.arange(7, dtype=np.float32)).astype(np.float32)
            fr["task"] = tasks[e] if tasks is not None else fr["prompt"]
            del fr["prompt"], fr["depths"]
        out.append(frames)
    return out


# ---------------------------------------------------------------------------------------------- helpers

def encode_png(img: np.ndarray) -> bytes:
    """uint8 HxWx3 RGB -> PNG file bytes, with FFmpeg's PNG encoder (no PIL)."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    cc = av.CodecContext.create("png", "w")
    cc.width, cc.height, cc.pix_fmt = img.shape[1], img.shape[0], "rgb24"
    frame = av.VideoFrame.from_ndarray(img, format="rgb24")
    return b"".join(bytes(p) for p in [*cc.encode(frame), *cc.encode(None)])


def _task(frame: dict) -> str:
    task = frame.get("task", frame.get("prompt"))
    if not isinstance(task, str):
        raise ValueError("every frame needs a 'task' (or 'prompt') string")
    return task


def _infer_feature(value: Any) -> dict[str, Any]:
    arr = np.asarray(value)
    dtype = "bool" if arr.dtype == np.bool_ else str(arr.dtype)
    if dtype == "float64":
        dtype = "float32"
    return {"dtype": dtype, "shape": [1] if arr.ndim == 0 else list(arr.shape), "names": None}


def _arrow_type(feat: dict[str, Any]) -> pa.DataType:
    base = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "int32": pa.int32(),
            "bool": pa.bool_()}[feat["dtype"]]
    shape = list(feat["shape"])
    if shape == [1]:
        return base
    if len(shape) != 1:
        raise ValueError(f"only 1-D extra features are supported, got shape {shape}")
    return pa.list_(base, shape[0])


def _hf_feature(feat: dict[str, Any]) -> dict[str, Any]:
    if feat["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": feat["dtype"], "_type": "Value"}
    return value if list(feat["shape"]) == [1] else {"feature": value, "length": feat["shape"][0], "_type": "List"}


def _column(values: list, typ: pa.DataType, np_dtype: str) -> pa.Array:
    if pa.types.is_fixed_size_list(typ):
        flat = np.asarray(values, dtype=np_dtype).reshape(-1)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=typ.value_type), typ.list_size)
    return pa.array(np.asarray(values, dtype=np_dtype).reshape(-1), type=typ)


def _stats(values: np.ndarray, is_image: bool, is_int: bool) -> dict[str, Any]:
    """LeRobot-style statistics: per dim, or per channel as (3, 1, 1) in [0, 1] for images."""
    n = len(values)
    if is_image:
        x = values.astype(np.float64) / 255.0  # N, H, W, C
        per_ch = x.reshape(-1, x.shape[-1])
        shape = lambda v: np.asarray(v).reshape(-1, 1, 1).tolist()  # noqa: E731
        out = {"min": shape(per_ch.min(0)), "max": shape(per_ch.max(0)), "mean": shape(per_ch.mean(0)),
               "std": shape(per_ch.std(0)), "count": [n]}
        for q in QUANTILES:
            out[f"q{round(q * 100):02d}"] = shape(np.quantile(per_ch, q, axis=0))
        return out
    x = values.reshape(n, -1)
    xf = x.astype(np.float64)
    mn, mx = (x.min(0), x.max(0))
    out = {"min": (mn.astype(np.int64) if is_int else mn.astype(np.float64)).tolist(),
           "max": (mx.astype(np.int64) if is_int else mx.astype(np.float64)).tolist(),
           "mean": xf.mean(0).tolist(), "std": xf.std(0).tolist(), "count": [n]}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(xf, q, axis=0).tolist()
    return out


def _stats_type(stat: str, is_image: bool, is_int: bool) -> pa.DataType:
    if stat == "count":
        return pa.list_(pa.int64())
    if is_image:
        return pa.list_(pa.list_(pa.list_(pa.float64())))
    return pa.list_(pa.int64() if is_int and stat in ("min", "max") else pa.float64())


def _encode_joined(path: Path, episodes: list[list[np.ndarray]], width: int, height: int, fps: float,
                   settings: VideoSettings) -> None:
    """Encode each episode into its own mp4, then join them without re-encoding (LeRobot's concat)."""
    with tempfile.TemporaryDirectory(prefix=".episodes-", dir=path.parent) as tmp:
        parts = []
        for i, frames in enumerate(episodes):
            part = Path(tmp) / f"episode-{i}.mp4"
            with VideoEncoder(part, width, height, fps, settings) as enc:
                for img in frames:
                    enc.write(img)
            parts.append(part)
        with av.open(str(path), "w", format="mp4") as out:
            ostream = None
            elapsed = Fraction(0)  # seconds written so far
            for part, frames in zip(parts, episodes):
                with av.open(str(part)) as inp:
                    istream = inp.streams.video[0]
                    if ostream is None:
                        ostream = out.add_stream_from_template(istream, opaque=True)
                    shift = int(elapsed / istream.time_base)
                    for packet in inp.demux(istream):
                        if packet.size == 0:
                            continue
                        packet.pts += shift
                        if packet.dts is not None:
                            packet.dts += shift
                        packet.stream = ostream
                        out.mux(packet)
                elapsed += Fraction(len(frames)) / Fraction(fps).limit_denominator(1001)


# ---------------------------------------------------------------------------------------------- writer

def write_lerobot_v3(root: str | Path, episodes: list[list[dict[str, Any]]] | None = None, *,
                     n_episodes: int = 3, lengths: int | Sequence[int] = 12, seed: int = 0,
                     size: tuple[int, int] = (32, 48), fps: float = 10, codec: str = "av1", gop: int = 2,
                     crf: int = 30, image_storage: str = "video", extra_features: dict[str, dict] | None = None,
                     robot_type: str | None = None, state_names: list[str] | None = None,
                     action_names: list[str] | None = None, episodes_per_file: int | None = None,
                     encode_per_episode: bool = False) -> LeRobotV3Dataset:
    """Write a LeRobot v3.0 dataset at ``root`` (which must not hold one yet).

    ``episodes`` lists each episode's frames: dicts with ``images`` ({camera: uint8 HxWx3}), ``state``,
    optionally ``action``, ``task`` (or ``prompt``), and any other key as an extra per-frame feature
    (e.g. ``"next.reward": np.float32(0.5)``; its feature spec is inferred unless ``extra_features``
    gives it). Without ``episodes``, :func:`synthetic_frames` (``n_episodes``, ``lengths``, ``seed``,
    ``size``) makes them. ``episodes_per_file`` splits data and videos into several files
    (default: everything in file-000).

    By default each video file is one encode of its episodes back to back, so an episode starts on a
    keyframe only where its first frame falls on the ``gop`` grid. ``encode_per_episode`` encodes every
    episode on its own and joins the files packet by packet (timestamps shifted), as LeRobot does:
    every episode then starts on a keyframe."""
    if image_storage not in ("video", "image"):
        raise ValueError(f"image_storage must be 'video' or 'image', got {image_storage!r}")
    root = Path(root)
    if (root / "meta" / "info.json").exists():
        raise FileExistsError(root / "meta" / "info.json")
    if episodes is None:
        episodes = synthetic_frames(n_episodes, lengths, seed, size)
    if not episodes or any(not ep for ep in episodes):
        raise ValueError("need at least one episode and one frame per episode")
    first = episodes[0][0]
    cams = list(first["images"])
    cam_keys = [IMAGE_PREFIX + c for c in cams]
    h, w = np.asarray(first["images"][cams[0]]).shape[:2]
    state_dim = int(np.asarray(first["state"]).size)
    has_action = "action" in first
    action_dim = int(np.asarray(first["action"]).size) if has_action else 0
    extra_keys = [k for k in first if k not in FRAME_KEYS]
    extra_specs = {k: dict((extra_features or {}).get(k) or _infer_feature(first[k])) for k in extra_keys}
    for spec in extra_specs.values():
        spec.setdefault("names", None)
    n_per_file = episodes_per_file or len(episodes)
    settings = VideoSettings(codec=codec, crf=crf, gop=gop)

    # tasks, by first use
    tasks: list[str] = []
    for ep in episodes:
        for fr in ep:
            if _task(fr) not in tasks:
                tasks.append(_task(fr))
    task_index = {t: i for i, t in enumerate(tasks)}

    # ---- features (cameras, state, action, extras, then LeRobot's default index features)
    features: dict[str, dict[str, Any]] = {}
    for key in cam_keys:
        feat = {"dtype": image_storage, "shape": [int(h), int(w), 3], "names": ["height", "width", "channels"]}
        features[key] = feat
    names = state_names or (list(STATE_NAMES) if state_dim == len(STATE_NAMES) else [f"s{i}" for i in range(state_dim)])
    features["observation.state"] = {"dtype": "float32", "shape": [state_dim], "names": names}
    if has_action:
        anames = action_names or (list(names) if action_dim == state_dim else [f"a{i}" for i in range(action_dim)])
        features["action"] = {"dtype": "float32", "shape": [action_dim], "names": anames}
    features.update(extra_specs)
    features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        features[k] = {"dtype": "int64", "shape": [1], "names": None}

    # ---- per-frame columns (numeric), per episode
    def frame_values(key: str, ep: list[dict], e: int, start: int) -> np.ndarray:
        n = len(ep)
        if key == "observation.state":
            return np.stack([np.asarray(f["state"], dtype=np.float32).reshape(-1) for f in ep])
        if key == "action":
            return np.stack([np.asarray(f["action"], dtype=np.float32).reshape(-1) for f in ep])
        if key == "timestamp":
            return (np.arange(n) / fps).astype(np.float32)
        if key == "frame_index":
            return np.arange(n, dtype=np.int64)
        if key == "episode_index":
            return np.full(n, e, dtype=np.int64)
        if key == "index":
            return np.arange(start, start + n, dtype=np.int64)
        if key == "task_index":
            return np.asarray([task_index[_task(f)] for f in ep], dtype=np.int64)
        spec = features[key]
        return np.stack([np.asarray(f[key], dtype=np.bool_ if spec["dtype"] == "bool" else spec["dtype"]).reshape(-1)
                         for f in ep])

    numeric = [k for k, f in features.items() if f["dtype"] not in ("video", "image")]
    starts = list(np.cumsum([0] + [len(ep) for ep in episodes[:-1]]).astype(int))

    # ---- data files
    ep_rows: list[dict[str, Any]] = []
    hf_meta = json.dumps({"info": {"features": {k: _hf_feature(f) for k, f in features.items()
                                                if f["dtype"] != "video"}}})
    for file_i in range(0, len(episodes), n_per_file):
        group = range(file_i, min(file_i + n_per_file, len(episodes)))
        cols: dict[str, pa.Array] = {}
        if image_storage == "image":
            struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
            for cam, key in zip(cams, cam_keys):
                cells = [{"bytes": encode_png(fr["images"][cam]), "path": f"frame-{t:06d}.png"}
                         for e in group for t, fr in enumerate(episodes[e])]
                cols[key] = pa.array(cells, type=struct)
        for key in numeric:
            spec = features[key]
            typ = (pa.list_(pa.float32(), spec["shape"][0]) if key in ("observation.state", "action")
                   else _arrow_type(spec))
            vals = np.concatenate([frame_values(key, episodes[e], e, starts[e]) for e in group])
            cols[key] = _column(list(vals), typ, "bool" if spec["dtype"] == "bool" else spec["dtype"])
        table = pa.table(cols).replace_schema_metadata({"huggingface": hf_meta})
        path = root / DATA_PATH.format(chunk_index=0, file_index=file_i // n_per_file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)

    # ---- videos: each camera's episodes back to back, one encoder per file
    pix_fmt = None
    if image_storage == "video":
        for cam, key in zip(cams, cam_keys):
            for file_i in range(0, len(episodes), n_per_file):
                path = root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=file_i // n_per_file)
                path.parent.mkdir(parents=True, exist_ok=True)
                group = [[np.asarray(fr["images"][cam], dtype=np.uint8) for fr in episodes[e]]
                         for e in range(file_i, min(file_i + n_per_file, len(episodes)))]
                if encode_per_episode:
                    _encode_joined(path, group, int(w), int(h), fps, settings)
                else:
                    with VideoEncoder(path, int(w), int(h), fps, settings) as enc:
                        for frames in group:
                            for img in frames:
                                enc.write(img)
                pix_fmt = pix_fmt or probe(path)["pix_fmt"]
        for key in cam_keys:
            features[key]["info"] = {
                "video.height": int(h), "video.width": int(w), "video.codec": CODEC_NAMES[codec],
                "video.pix_fmt": pix_fmt, "video.is_depth_map": False, "video.fps": fps, "video.channels": 3,
                "has_audio": False}

    # ---- meta/episodes
    for e, ep in enumerate(episodes):
        file_i = e // n_per_file
        row: dict[str, Any] = {
            "episode_index": e, "tasks": list(dict.fromkeys(_task(f) for f in ep)), "length": len(ep),
            "data/chunk_index": 0, "data/file_index": file_i,
            "dataset_from_index": starts[e], "dataset_to_index": starts[e] + len(ep)}
        if image_storage == "video":
            seg0 = sum(len(x) for x in episodes[file_i * n_per_file: e])
            for key in cam_keys:
                row[f"videos/{key}/chunk_index"] = 0
                row[f"videos/{key}/file_index"] = file_i
                row[f"videos/{key}/from_timestamp"] = seg0 / fps
                row[f"videos/{key}/to_timestamp"] = (seg0 + len(ep)) / fps
        for key, feat in features.items():
            is_img = feat["dtype"] in ("video", "image")
            vals = (np.stack([np.asarray(f["images"][key[len(IMAGE_PREFIX):]]) for f in ep]) if is_img
                    else frame_values(key, ep, e, starts[e]))
            for stat, v in _stats(vals, is_img, feat["dtype"].startswith("int")).items():
                row[f"stats/{key}/{stat}"] = v
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        ep_rows.append(row)
    schema_fields = []
    for name in ep_rows[0]:
        if name == "tasks":
            typ = pa.list_(pa.string())
        elif name.endswith("_timestamp"):
            typ = pa.float64()
        elif name.startswith("stats/"):
            key, stat = name[len("stats/"):].rsplit("/", 1)
            feat = features[key]
            typ = _stats_type(stat, feat["dtype"] in ("video", "image"), feat["dtype"].startswith("int"))
        else:
            typ = pa.int64()
        schema_fields.append(pa.field(name, typ))
    path = root / EPISODES_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows, schema=pa.schema(schema_fields)), path)

    # ---- meta/tasks.parquet: task_index with the task string as the (pandas) index column
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}}
    tasks_table = pa.table({"task_index": pa.array(range(len(tasks)), type=pa.int64()),
                            "__index_level_0__": pa.array(tasks, type=pa.large_string())})
    pq.write_table(tasks_table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}),
                   root / "meta" / "tasks.parquet")

    # ---- meta/stats.json (over all frames)
    stats = {}
    for key, feat in features.items():
        is_img = feat["dtype"] in ("video", "image")
        vals = (np.concatenate([np.stack([np.asarray(f["images"][key[len(IMAGE_PREFIX):]]) for f in ep])
                                for ep in episodes]) if is_img
                else np.concatenate([frame_values(key, ep, e, starts[e]) for e, ep in enumerate(episodes)]))
        stats[key] = _stats(vals, is_img, feat["dtype"].startswith("int"))
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4), encoding="utf-8")

    # ---- meta/info.json
    total = sum(len(ep) for ep in episodes)
    info = {
        "codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": len(episodes),
        "total_frames": total, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if image_storage == "video" else None, "features": features}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4), encoding="utf-8")
    return LeRobotV3Dataset(root=root, fps=fps, episodes=episodes, tasks=tasks, camera_keys=cam_keys,
                            features=features, image_storage=image_storage, episodes_per_file=n_per_file, gop=gop,
                            encode_per_episode=encode_per_episode, starts=starts)
