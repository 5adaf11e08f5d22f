"""Dexdata -> LeRobot dataset (v3.0 layout, its names in ``lerobot_layout.py``), for LeRobot's own ``LeRobotDataset``.

Each episode becomes rows of ``data/chunk-000/file-000.parquet`` (state, action, the extra keys LeRobot can
hold, timestamps and indices) and, per camera, a segment of ``videos/observation.images.<camera>/chunk-000/
file-000.mp4``, where the episodes follow one another. A camera's episode video is copied packet by packet
(no re-encoding) when it is one video holding exactly the episode's frames in order, at the dataset's frame
rate from time 0, and starting on a keyframe; an episode whose stream differs from the one before it (codec,
size, encoder settings) starts a new file. Any other episode (image files, reordered or shared frames, a
video of another length or size) is decoded and re-encoded with the given video settings (default: the
dataset's own), one encode per episode, so every episode starts on a keyframe; the report names each one and
why. Data, episode and video files are split where they would pass LeRobot's default sizes.

Mapping: ``state`` -> ``observation.state``, ``action`` (stored, or the next-state rule's) -> ``action``,
``prompt`` -> the task, camera ``cam`` -> ``observation.images.cam``; an extra key that holds a number, a
boolean, a string or a fixed-length list of numbers on every frame -> a feature of its own name (floats as
float32 where every value is exact in float32, else float64). What LeRobot has no place for (depth views,
other extra keys, ``is_robot``, per-episode records, non-delta and periodic dims, the action meaning) is
listed in the report's ``skipped``. The dataset appears at DEST only once complete (it is written into a
hidden sibling folder, then renamed).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from ..episode import RESERVED_KEYS, EpisodeTable, is_media_key
from ..errors import DexdataError
from ..fsio import tmp_name
from ..meta import META_FILE, CameraSpec, VideoSettings
from ..paths import JSONL_DIR, VIDEO_DIR
from ..reader import DexdataReader
from ..video import VideoEncoder
from .lerobot_layout import (ACTION_KEY, CHUNKS_SIZE, CODEBASE_VERSION, DATA_CHUNK, DATA_FILE, DATA_FILE_MB,
                             DATA_PATH, EPISODES_CHUNK, EPISODES_FILE, EPISODES_PATH, IMAGE_PREFIX, INDEX_FEATURES,
                             INFO_FILE, STATE_KEY, STATS_FILE, TASK_COLUMN, TASKS_FILE, VIDEO_FILE_MB,
                             VIDEO_PATH, camera_key, next_file, stats_column, video_column)
from .lerobot_stats import (aggregate, image_stats, sample_indices, shrink, stats_type, vector_stats)

RESERVED_FEATURES = (*INDEX_FEATURES, STATE_KEY, ACTION_KEY, "task")  # LeRobot's own names ("task": each item's)
_ARROW_TYPES = {"bool": pa.bool_(), "int64": pa.int64(), "float32": pa.float32(), "float64": pa.float64(),
                "string": pa.string()}
_F32_MAX = float(np.finfo(np.float32).max)
_ENCODE_BATCH = 32  # frames decoded at a time for a re-encode


@dataclass
class ExportReport:
    episodes: int = 0
    frames: int = 0
    videos_copied: int = 0  # episode videos whose packets were copied
    videos_reencoded: int = 0
    reencoded: list[str] = field(default_factory=list)  # "<episode>/<camera>: why", one per re-encoded video
    skipped: list[str] = field(default_factory=list)  # what the LeRobot dataset has no place for
    derived_actions: int = 0  # episodes without stored actions: the next-state rule's actions were written


# ---------------------------------------------------------------------------------------------- extra keys

@dataclass
class _Extra:
    """What one extra key holds on the frames seen so far."""

    kind: str  # bool | int | float | string
    length: int | None  # None: one value per frame; else a list of this length
    f32: bool = True  # every float so far is exact in float32
    frames: int = 0

    def feature(self) -> dict[str, Any]:
        dtype = {"bool": "bool", "int": "int64", "string": "string"}.get(self.kind)
        dtype = dtype or ("float32" if self.f32 else "float64")
        return {"dtype": dtype, "shape": [1 if self.length is None else self.length], "names": None}


def _kind(value: Any) -> tuple[str, int | None] | None:
    """(kind, list length or None) of a jsonl value a LeRobot feature can hold; None for anything else."""
    if isinstance(value, bool):
        return "bool", None
    if isinstance(value, int):
        return ("int", None) if -2**63 <= value < 2**63 else None
    if isinstance(value, float):
        return ("float", None) if math.isfinite(value) else None
    if isinstance(value, str):
        return "string", None
    if isinstance(value, list) and value:
        kinds = {_kind(v) for v in value}
        if len(kinds) == 1 and (k := next(iter(kinds))) is not None and k[1] is None and k[0] != "string":
            return k[0], len(value)
        if kinds <= {("int", None), ("float", None)}:
            return "float", len(value)
    return None


def _f32_exact(value: Any) -> bool:
    arr = np.asarray(value, dtype=np.float64)
    return bool(np.all(np.abs(arr) <= _F32_MAX) and np.all(arr.astype(np.float32).astype(np.float64) == arr))


def _see_extra(extras: dict[str, _Extra | str], key: str, value: Any) -> None:
    """Fold one frame's value of ``key`` into what the key holds (a reason string once it cannot be exported)."""
    spec = extras.get(key)
    if isinstance(spec, str):
        return
    kind = _kind(value)
    if kind is None:
        extras[key] = "values that are not numbers, booleans, strings or lists of numbers"
        return
    if spec is None:
        spec = extras[key] = _Extra(*kind)
    elif (spec.kind, spec.length) != kind:
        if {spec.kind, kind[0]} == {"int", "float"} and spec.length == kind[1]:
            spec.kind = "float"
        else:
            extras[key] = "values of different kinds or lengths on different frames"
            return
    if spec.f32 and kind[0] in ("float", "int") and spec.kind == "float":
        spec.f32 = _f32_exact(value)
    spec.frames += 1


def _lines(table: EpisodeTable) -> list[dict[str, Any]]:
    """Every jsonl line of an episode, parsed (extra keys included)."""
    raw = table.path.read_bytes()
    offs = table.line_offsets
    return [json.loads(raw[offs[t]: offs[t + 1]]) for t in range(len(table))]


# ---------------------------------------------------------------------------------------------- planning

@dataclass
class _Plan:
    reader: DexdataReader
    cameras: list[CameraSpec]  # RGB views exported as videos
    state_dim: int
    action_dim: int
    extras: dict[str, _Extra]  # exported extra keys
    tasks: dict[str, int]  # task string -> task_index, by first use


def _open_dataset(src: Path) -> DexdataReader:
    if not src.is_dir():
        raise DexdataError(src, "no such dataset folder")
    if not (src / META_FILE).exists():
        if not (src / JSONL_DIR).is_dir():
            raise DexdataError(src, f"not a Dexdata dataset: no {META_FILE} and no {JSONL_DIR}/ folder")
        raise DexdataError(src / META_FILE, "missing: without it the frame rate is unknown (write one with "
                                            "`dexvla data init`, then export)")
    reader = DexdataReader(src, write_cache=False)
    if not reader.num_episodes:
        raise DexdataError(src, "holds no episodes: nothing to export")
    return reader


def _check_dest(dst: Path) -> None:
    if dst.exists() and not dst.is_dir():
        raise DexdataError(dst, "exists and is not a folder")
    if dst.is_dir() and any(dst.iterdir()):
        raise DexdataError(dst, "exists and is not empty: export into a new (or empty) folder")


def _plan(reader: DexdataReader, rep: ExportReport) -> _Plan:
    """Check every episode against the first (same cameras, dims) and find the extra keys to export, before
    anything is written."""
    meta = reader.meta
    cams = list(meta.cameras)
    want = sorted(c.key for c in cams)
    rep.skipped += [f"depth view of {c.name} (LeRobot's videos are RGB)" for c in cams if c.depth]
    extras: dict[str, _Extra | str] = {}
    tasks: dict[str, int] = {}
    dims: tuple[int, int, str] | None = None
    total = not_robot = 0
    for e in range(reader.num_episodes):
        table = reader.table(e)
        views = sorted(k for k in table.media if k.startswith("images_"))
        if views != want:
            names = {c.key: c.name for c in cams}
            raise DexdataError(table.path, f"has the views {views}, the dataset's cameras are {want} "
                                           f"({', '.join(names[k] for k in want) or 'none'}): a LeRobot dataset "
                                           f"has the same cameras in every episode")
        ds, da = table.state.shape[1], table.action.shape[1]
        if ds == 0:
            raise DexdataError(table.path, "its frames carry no state: LeRobot needs observation.state on every frame")
        if dims is None:
            dims = (ds, da, table.name)
        elif (ds, da) != dims[:2]:
            raise DexdataError(table.path, f"state/action have {ds}/{da} values, episode {dims[2]}'s {dims[0]}/"
                                           f"{dims[1]}: a LeRobot dataset has one shape per feature")
        for p in table.prompts:
            tasks.setdefault(p, len(tasks))
        rep.derived_actions += not table.action_stored
        not_robot += int((~table.is_robot).sum())
        total += len(table)
        for line in _lines(table):
            for k, v in line.items():
                if k not in RESERVED_KEYS and not is_media_key(k):
                    _see_extra(extras, k, v)
    keep: dict[str, _Extra] = {}
    for k, spec in extras.items():
        if k in RESERVED_FEATURES or k.startswith(IMAGE_PREFIX):
            rep.skipped.append(f"extra key {k!r} (a name LeRobot uses itself)")
        elif "/" in k:
            rep.skipped.append(f"extra key {k!r} (LeRobot's feature names hold no '/')")
        elif isinstance(spec, str):
            rep.skipped.append(f"extra key {k!r} ({spec})")
        elif spec.frames < total:
            rep.skipped.append(f"extra key {k!r} (missing on {total - spec.frames} of {total} frames)")
        else:
            keep[k] = spec
    if not_robot:
        rep.skipped.append(f"is_robot (false on {not_robot} frames, exported as ordinary frames)")
    rep.skipped += [f"{what} (meta.json)" for what, on in (
        ("non_delta_dims", meta.non_delta_dims), ("periodic_dims", meta.periodic_dims),
        (f"action_meaning {meta.action_meaning!r}", meta.action_meaning != "absolute")) if on]
    assert dims is not None
    return _Plan(reader, cams, dims[0], dims[1], keep, tasks)


# ---------------------------------------------------------------------------------------------- files

class _Numbering:
    """The (chunk, file) numbers of one series of files: a new file when the current one would pass
    ``max_bytes`` (or when asked for one)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.chunk = self.file = 0
        self.bytes = self.items = 0

    def place(self, nbytes: int, fresh: bool = False) -> bool:
        """Count an item of ``nbytes`` in; True when it starts a new file."""
        new = self.items > 0 and (fresh or self.bytes + nbytes > self.max_bytes)
        if new:
            self.chunk, self.file = next_file(self.chunk, self.file)
            self.bytes = self.items = 0
        self.bytes += nbytes
        self.items += 1
        return new


class _ParquetSeries:
    """Tables appended to numbered parquet files (``template``), each file written once it is complete."""

    def __init__(self, root: Path, template: str, max_bytes: int):
        self.root, self.template = root, template
        self.numbers = _Numbering(max_bytes)
        self._tables: list[pa.Table] = []

    def place(self, nbytes: int) -> tuple[int, int]:
        """The (chunk, file) of the next table, of ``nbytes``: the current file, or the next once it would pass
        the size (then the current one is written)."""
        where = (self.numbers.chunk, self.numbers.file)
        if self.numbers.place(nbytes):
            self._flush(*where)
        return self.numbers.chunk, self.numbers.file

    def append(self, table: pa.Table) -> None:
        """Add a table to the file :meth:`place` named (written when the file is complete)."""
        self._tables.append(table)

    def _flush(self, chunk: int, file: int) -> None:
        path = self.root / self.template.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(self._tables), path)
        self._tables = []

    def close(self) -> None:
        if self._tables:
            self._flush(self.numbers.chunk, self.numbers.file)


@dataclass
class _Source:
    """One episode's video of one camera, ready to be appended: its stream and its packets in decode order."""

    stream: av.VideoStream
    packets: list[av.Packet]
    tick: int  # stream time-base units per frame
    params: tuple  # what must match for two sources to share a file

    @property
    def nbytes(self) -> int:
        return sum(p.size for p in self.packets)


def _source(container: av.container.InputContainer, n: int, cam: CameraSpec, rate: Fraction) -> _Source | str:
    """The video of ``container`` as a source of ``n`` frames, or why its packets cannot be copied."""
    if not container.streams.video:
        return "its file holds no video stream"
    stream = container.streams.video[0]
    cc = stream.codec_context
    if (cc.width, cc.height) != (cam.width, cam.height):
        return f"its video is {cc.width}x{cc.height}, the camera {cam.width}x{cam.height}"
    tick = 1 / (rate * stream.time_base)
    if tick.denominator != 1:
        return f"its time base {stream.time_base} does not hold the frame rate"
    packets = [p for p in container.demux(stream) if p.size]
    if len(packets) != n:
        return f"its video has {len(packets)} frames, the episode {n}"
    if any(p.pts is None for p in packets) or sorted(p.pts for p in packets) != [i * tick.numerator for i in range(n)]:
        return "its frames are not at the dataset's frame rate from time 0"
    if not packets[0].is_keyframe:
        return "it does not start on a keyframe"
    params = (cc.codec.canonical_name, cc.width, cc.height, cc.pix_fmt, bytes(cc.extradata or b""), stream.time_base,
              tick.numerator)
    return _Source(stream, packets, tick.numerator, params)


class _VideoSeries:
    """One camera's mp4 files: episodes' packets appended back to back (timestamps shifted), a new file when an
    episode's stream differs from the file's or the file would pass ``max_bytes``."""

    def __init__(self, root: Path, key: str, rate: Fraction, max_bytes: int):
        self.root, self.key, self.rate = root, key, rate
        self.numbers = _Numbering(max_bytes)
        self._out: av.container.OutputContainer | None = None
        self._stream: av.VideoStream | None = None
        self._params: tuple | None = None
        self.frames = 0  # in the current file
        self.first: dict[str, Any] | None = None  # codec and pixel format of the first file, for info.json

    def path(self, chunk: int, file: int) -> Path:
        return self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=chunk, file_index=file)

    def append(self, src: _Source, n: int) -> tuple[int, int, float, float]:
        """Append an episode; returns (chunk, file, from_timestamp, to_timestamp)."""
        if self.numbers.place(src.nbytes, fresh=src.params != self._params):
            self.close()
        if self._out is None:
            path = self.path(self.numbers.chunk, self.numbers.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._out = av.open(str(path), "w", format="mp4")
            self._stream = self._out.add_stream_from_template(src.stream, opaque=True)
            self._params, self.frames = src.params, 0
            if self.first is None:
                cc = src.stream.codec_context
                self.first = {"codec": cc.codec.canonical_name, "pix_fmt": cc.pix_fmt}
        shift = self.frames * src.tick
        for p in src.packets:
            p.pts += shift
            if p.dts is not None:
                p.dts += shift
            p.stream = self._stream
            self._out.mux(p)
        t0 = float(Fraction(self.frames) / self.rate)
        self.frames += n
        return self.numbers.chunk, self.numbers.file, t0, float(Fraction(self.frames) / self.rate)

    def close(self) -> None:
        if self._out is not None:
            self._out.close()
            self._out = self._stream = None


# ---------------------------------------------------------------------------------------------- export

def export_lerobot(src: str | Path, dst: str | Path, video: VideoSettings | None = None, progress: bool = True,
                   data_file_mb: float = DATA_FILE_MB, video_file_mb: float = VIDEO_FILE_MB) -> ExportReport:
    """Write the Dexdata dataset at ``src`` as a LeRobot v3.0 dataset at ``dst`` (a new or empty folder).

    ``video``: the settings of re-encoded episodes (default: the dataset's own). ``data_file_mb`` and
    ``video_file_mb``: where a new data (or episodes) parquet file and a new mp4 file start."""
    src, dst = Path(src), Path(dst)
    reader = _open_dataset(src)
    try:
        _check_dest(dst)
        rep = ExportReport()
        plan = _plan(reader, rep)
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = tmp_name(dst)
        tmp.mkdir()
        try:
            _write(plan, tmp, video or reader.meta.video, rep, progress, int(data_file_mb * 2**20),
                   int(video_file_mb * 2**20))
            if dst.exists():
                dst.rmdir()  # empty (checked above)
            os.replace(tmp, dst)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    finally:
        reader.close()
    return rep


def _features(plan: _Plan) -> dict[str, dict[str, Any]]:
    """info.json's features (the cameras' ``info`` is filled in once their videos are written)."""
    meta = plan.reader.meta
    feats: dict[str, dict[str, Any]] = {}
    for cam in plan.cameras:
        feats[camera_key(cam.name)] = {"dtype": "video", "shape": [cam.height, cam.width, 3],
                                       "names": ["height", "width", "channels"]}
    feats[STATE_KEY] = {"dtype": "float32", "shape": [plan.state_dim], "names": meta.state_names}
    names = meta.action_names if meta.action_names is not None and len(meta.action_names) == plan.action_dim else None
    feats[ACTION_KEY] = {"dtype": "float32", "shape": [plan.action_dim], "names": names}
    feats.update({k: spec.feature() for k, spec in plan.extras.items()})
    feats["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for k in INDEX_FEATURES[1:]:
        feats[k] = {"dtype": "int64", "shape": [1], "names": None}
    return feats


def _arrow_type(feature: dict[str, Any]) -> pa.DataType:
    base = _ARROW_TYPES[feature["dtype"]]
    return base if feature["shape"] == [1] else pa.list_(base, feature["shape"][0])


def _column(values: Any, feature: dict[str, Any]) -> pa.Array:
    typ = _arrow_type(feature)
    if feature["dtype"] == "string":
        return pa.array(values, type=typ)
    arr = np.asarray(values, dtype=np.dtype(feature["dtype"]))
    if pa.types.is_fixed_size_list(typ):
        return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1), type=typ.value_type), typ.list_size)
    return pa.array(arr.reshape(-1), type=typ)


def _frame_values(plan: _Plan, e: int, table: EpisodeTable, start: int, fps: float) -> dict[str, Any]:
    """An episode's per-frame values by feature: arrays (N x D) for numbers, lists for strings."""
    n = len(table)
    values: dict[str, Any] = {STATE_KEY: table.state, ACTION_KEY: table.action}
    if plan.extras:
        lines = _lines(table)
        for k in plan.extras:
            values[k] = [ln[k] for ln in lines]
    values["timestamp"] = (np.arange(n) / fps).astype(np.float32)
    values["frame_index"] = np.arange(n, dtype=np.int64)
    values["episode_index"] = np.full(n, e, dtype=np.int64)
    values["index"] = np.arange(start, start + n, dtype=np.int64)
    values["task_index"] = np.array([plan.tasks[p] for p in table.prompts], dtype=np.int64)
    return values


def _write(plan: _Plan, root: Path, settings: VideoSettings, rep: ExportReport, progress: bool, data_bytes: int,
           video_bytes: int) -> None:
    reader, meta = plan.reader, plan.reader.meta
    fps = float(meta.fps)
    rate = Fraction(fps).limit_denominator(1001)
    feats = _features(plan)
    frame_feats = {k: f for k, f in feats.items() if f["dtype"] != "video"}
    schema = pa.schema([pa.field(k, _arrow_type(f)) for k, f in frame_feats.items()])
    data = _ParquetSeries(root, DATA_PATH, data_bytes)
    episodes = _ParquetSeries(root, EPISODES_PATH, data_bytes)
    videos = {cam.name: _VideoSeries(root, camera_key(cam.name), rate, video_bytes) for cam in plan.cameras}
    ep_schema: pa.Schema | None = None
    all_stats: list[dict[str, dict[str, np.ndarray]]] = []
    start = 0
    try:
        for e in tqdm(range(reader.num_episodes), desc="episodes", unit="ep", disable=not progress, leave=False):
            table = reader.table(e)
            n = len(table)
            values = _frame_values(plan, e, table, start, fps)
            frames = pa.Table.from_arrays([_column(values[k], f) for k, f in frame_feats.items()], schema=schema)
            chunk, file = data.place(frames.nbytes)
            data.append(frames)
            row: dict[str, Any] = {"episode_index": e, "tasks": list(dict.fromkeys(table.prompts)), "length": n,
                                   DATA_CHUNK: chunk, DATA_FILE: file, "dataset_from_index": start,
                                   "dataset_to_index": start + n}
            stats: dict[str, dict[str, np.ndarray]] = {}
            for cam in plan.cameras:
                key = camera_key(cam.name)
                where, sample = _camera_episode(plan, e, table, cam, videos[cam.name], settings, rate, root, rep)
                for col, v in zip(("chunk_index", "file_index", "from_timestamp", "to_timestamp"), where):
                    row[video_column(key, col)] = v
                stats[key] = image_stats(np.stack([shrink(f) for f in sample]))
            for k, f in frame_feats.items():
                if f["dtype"] != "string":
                    stats[k] = vector_stats(np.asarray(values[k], dtype=np.dtype(f["dtype"])), f["dtype"] == "int64")
            for k, st in stats.items():
                for s, v in st.items():
                    row[stats_column(k, s)] = v.tolist()
            row[EPISODES_CHUNK] = row[EPISODES_FILE] = 0  # its own place, known once its size is
            if ep_schema is None:
                ep_schema = _episodes_schema(row, feats)
            row[EPISODES_CHUNK], row[EPISODES_FILE] = episodes.place(pa.Table.from_pylist([row], ep_schema).nbytes)
            episodes.append(pa.Table.from_pylist([row], schema=ep_schema))
            all_stats.append(stats)
            rep.episodes += 1
            rep.frames += n
            start += n
    finally:
        for v in videos.values():
            v.close()
    data.close()
    episodes.close()
    for cam in plan.cameras:
        first = videos[cam.name].first or {}
        feats[camera_key(cam.name)]["info"] = {
            "video.height": cam.height, "video.width": cam.width, "video.codec": first.get("codec"),
            "video.pix_fmt": first.get("pix_fmt"), "video.is_depth_map": False, "video.fps": _number(fps),
            "video.channels": 3, "has_audio": False}
    _write_tasks(root, plan.tasks)
    stats_json = {k: {s: v.tolist() for s, v in aggregate([st[k] for st in all_stats]).items()}
                  for k in all_stats[0]}
    (root / STATS_FILE).write_text(json.dumps(stats_json, indent=4), encoding="utf-8")
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": meta.robot, "total_episodes": rep.episodes,
            "total_frames": rep.frames, "total_tasks": len(plan.tasks), "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": _number(data_bytes / 2**20),
            "video_files_size_in_mb": _number(video_bytes / 2**20),
            "fps": _number(fps), "splits": {"train": f"0:{rep.episodes}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if plan.cameras else None, "features": feats}
    (root / INFO_FILE).write_text(json.dumps(info, indent=4), encoding="utf-8")


def _number(x: float) -> int | float:
    return int(x) if float(x).is_integer() else x


def _episodes_schema(row: dict[str, Any], feats: dict[str, dict[str, Any]]) -> pa.Schema:
    fields = []
    for name in row:
        if name == "tasks":
            typ = pa.list_(pa.string())
        elif name.endswith("_timestamp"):
            typ = pa.float64()
        elif name.startswith("stats/"):
            key, stat = name[len("stats/"):].rsplit("/", 1)
            typ = stats_type(feats[key], stat)
        else:
            typ = pa.int64()
        fields.append(pa.field(name, typ))
    return pa.schema(fields)


def _write_tasks(root: Path, tasks: dict[str, int]) -> None:
    """meta/tasks.parquet: task_index, with the task strings as the (pandas) index, in task_index order."""
    names = sorted(tasks, key=tasks.__getitem__)
    pandas_meta = {
        "index_columns": [TASK_COLUMN],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": None, "field_name": TASK_COLUMN, "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}}
    table = pa.table({"task_index": pa.array([tasks[t] for t in names], type=pa.int64()),
                      TASK_COLUMN: pa.array(names, type=pa.string())})
    path = root / TASKS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def _camera_episode(plan: _Plan, e: int, table: EpisodeTable, cam: CameraSpec, out: _VideoSeries,
                    settings: VideoSettings, rate: Fraction, root: Path, rep: ExportReport
                    ) -> tuple[tuple[int, int, float, float], list[np.ndarray]]:
    """Append episode ``e``'s view of ``cam`` to its camera's videos (copied where it can be, else re-encoded);
    returns where it went and the frames its statistics are taken from."""
    reader, n = plan.reader, len(table)
    sample = [int(i) for i in sample_indices(n)]
    col = table.media[cam.key]
    why: str | _Source
    if col.kind != "video":
        why = "stored as image files"
    elif len(col.urls) > 1 or not np.array_equal(col.frame_idx, np.arange(n)):
        why = "its frames are not one video's frames 0..N-1 in order"
    else:
        path = reader.root / VIDEO_DIR / col.urls[0]
        try:
            inp = av.open(str(path))
        except (av.error.FFmpegError, OSError) as err:
            raise DexdataError(path, f"cannot read it: {err}") from None
        with inp:
            try:
                why = _source(inp, n, cam, rate)
            except av.error.FFmpegError as err:
                raise DexdataError(path, f"cannot read it: {err}") from None
            if isinstance(why, _Source):
                where = out.append(why, n)
        if isinstance(why, _Source):
            rep.videos_copied += 1
            return where, reader.frames(e, cam.key, sample)
    rep.videos_reencoded += 1
    rep.reencoded.append(f"{table.name}/{cam.name}: {why}")
    tmp = tmp_name(root / f"{cam.name}.mp4")
    wanted = set(sample)
    frames: list[np.ndarray] = []
    try:
        with VideoEncoder(tmp, cam.width, cam.height, float(reader.meta.fps), settings) as enc:
            for a in range(0, n, _ENCODE_BATCH):
                idx = list(range(a, min(a + _ENCODE_BATCH, n)))
                for t, img in zip(idx, reader.frames(e, cam.key, idx, size=cam.size)):
                    enc.write(img)
                    if t in wanted:
                        frames.append(img)
        with av.open(str(tmp)) as inp:
            src = _source(inp, n, cam, rate)
            if not isinstance(src, _Source):  # our own encode: a bug, not bad input
                raise RuntimeError(f"re-encoded video of {table.name}/{cam.name} cannot be appended: {src}")
            where = out.append(src, n)
    finally:
        tmp.unlink(missing_ok=True)
    return where, frames
