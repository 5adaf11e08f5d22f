"""LeRobot dataset (v3.0 layout, its names in ``lerobot_layout.py``) -> Dexdata.

Each episode's video segment is copied packet by packet into its own mp4 (no re-encoding) when it
starts on a keyframe and the copy has exactly the episode's frames; otherwise it is decoded and
re-encoded with the target dataset's video settings. ``observation.state`` becomes ``state``,
``action`` stays ``action``, the task string becomes ``prompt``, every other non-index feature is kept
under its own name as an extra key, and camera names drop the ``observation.images.`` prefix.
"""

from __future__ import annotations

import io
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from ..errors import DexdataError
from ..meta import CameraSpec, DatasetMeta, VideoSettings, read_json
from ..video import frame_array, read_image
from ..writer import DexdataWriter
from .lerobot_layout import (ACTION_KEY, CODEBASE_VERSION, DATA_CHUNK, DATA_FILE, EPISODES_DIR, INDEX_FEATURES,
                             INFO_FILE, STATE_KEY, TASK_COLUMN, TASKS_FILE, camera_name, feature_names, video_column)


@dataclass
class ConvertReport:
    episodes: int = 0
    frames: int = 0
    videos_copied: int = 0
    videos_reencoded: int = 0
    skipped_features: list[str] = field(default_factory=list)


def _read_info(src: Path) -> dict[str, Any]:
    path = src / INFO_FILE
    if not path.exists():
        raise DexdataError(path, "missing: not a LeRobot dataset")
    info = read_json(path, "LeRobot info")
    if not isinstance(info, dict):
        raise DexdataError(path, "must hold a JSON object")
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise DexdataError(path, f"codebase_version is {version!r}; only the {CODEBASE_VERSION} layout is supported "
                                 f"(convert older datasets with LeRobot's v2.1 -> v3.0 script first)")
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise DexdataError(path, f"missing {key!r}")
    fps = info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < 1e6:
        raise DexdataError(path, f"fps must be a positive number, got {fps!r}")
    feats = info["features"]
    if not isinstance(feats, dict) or not all(isinstance(v, dict) for v in feats.values()):
        raise DexdataError(path, "features must map names to objects")
    for name, feat in feats.items():
        if name in (STATE_KEY, ACTION_KEY) or feat.get("dtype") in ("video", "image"):
            shape = feat.get("shape")
            if not (isinstance(shape, list) and shape and all(isinstance(d, int) and d > 0 for d in shape)):
                raise DexdataError(path, f"features.{name}.shape must be a list of positive integers, got {shape!r}")
    if any(f.get("dtype") == "video" for f in feats.values()) and not isinstance(info.get("video_path"), str):
        raise DexdataError(path, "has video features but no 'video_path' template")
    return info


def _column(table: pa.Table, name: str, where: Path) -> np.ndarray:
    if name not in table.column_names:
        raise DexdataError(where, f"no column {name!r}")
    col = table.column(name).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), -1) if len(col) else flat.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False)


def _read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as e:
        raise DexdataError(path, f"not a readable parquet file: {e}") from None


def _read_tasks(src: Path) -> dict[int, str]:
    path = src / TASKS_FILE
    if not path.exists():
        raise DexdataError(path, "missing")
    t = _read_parquet(path)
    if "task_index" not in t.column_names:
        raise DexdataError(path, "no 'task_index' column")
    idx = t.column("task_index").to_pylist()
    names = next((c for c in ("task", TASK_COLUMN) if c in t.column_names), None)
    if names is None:
        raise DexdataError(path, "no task column ('task' or the pandas index)")
    return dict(zip(idx, t.column(names).to_pylist()))


def _read_episodes(src: Path) -> list[dict[str, Any]]:
    files = sorted((src / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
    if not files:
        raise DexdataError(src / EPISODES_DIR, "no episode metadata files")
    rows: list[dict[str, Any]] = []
    for f in files:
        names = _read_parquet(f).column_names
        for r in _read_parquet(f, columns=[c for c in names if not c.startswith("stats/")]).to_pylist():
            rows.append(_EpisodeRow(r, f))
    return sorted(rows, key=lambda r: r["episode_index"])


class _EpisodeRow(dict):
    """One row of meta/episodes; a missing column is an error naming the file it came from."""

    def __init__(self, row: dict[str, Any], path: Path):
        super().__init__(row)
        self.path = path

    def __missing__(self, key: str) -> Any:
        raise DexdataError(self.path, f"no column {key!r}")


def _segment_frames(container: av.container.InputContainer, stream: av.VideoStream, t0: float, t1: float,
                    fps: float) -> tuple[list, bool]:
    """Packets (decode order) of the frames with t0 <= time < t1; and whether the first is a keyframe."""
    tb = float(stream.time_base)
    half = 0.5 / fps
    container.seek(max(int((t0 - half) / tb), 0), stream=stream, backward=True, any_frame=False)
    packets = []
    for p in container.demux(stream):
        if p.pts is None or not p.size:
            continue
        ts = p.pts * tb
        if p.dts is not None and p.dts * tb >= t1 - half and ts >= t1 - half:
            break
        if t0 - half <= ts < t1 - half:
            packets.append(p)
    first_key = bool(packets) and packets[0].is_keyframe
    return packets, first_key


def _copy_segment(video: Path, t0: float, t1: float, fps: float, length: int, out: Path) -> bool:
    """Copy an episode's packets into ``out`` without re-encoding; False when that cannot be exact."""
    with av.open(str(video)) as inp:
        stream = inp.streams.video[0]
        packets, first_key = _segment_frames(inp, stream, t0, t1, fps)
        if len(packets) != length or not first_key:
            return False
        base = min(p.pts for p in packets)
        base_dts = min(p.dts if p.dts is not None else p.pts for p in packets)
        shift = min(base, base_dts)
        with av.open(str(out), "w", format="mp4") as dst:
            ostream = dst.add_stream_from_template(stream, opaque=True)
            for p in packets:
                p.pts -= shift
                if p.dts is not None:
                    p.dts -= shift
                p.stream = ostream
                dst.mux(p)
    with av.open(str(out)) as chk:
        n = sum(1 for _ in chk.decode(video=0))
    return n == length


def _decode_segment(video: Path, t0: float, t1: float, fps: float, size: tuple[int, int]) -> Iterator[np.ndarray]:
    half = 0.5 / fps
    with av.open(str(video)) as inp:
        stream = inp.streams.video[0]
        tb = float(stream.time_base)
        inp.seek(max(int((t0 - half) / tb), 0), stream=stream, backward=True, any_frame=False)
        for frame in inp.decode(stream):
            if frame.pts is None:
                raise ValueError("a frame has no timestamp")
            ts = frame.pts * tb
            if ts < t0 - half:
                continue
            if ts >= t1 - half:
                break
            yield frame_array(frame, size)


def _decode_image_cell(cell: Any, src: Path) -> np.ndarray:
    """An image stored in parquet ({'bytes': ..., 'path': ...}) as uint8 HxWx3."""
    data = cell.get("bytes") if isinstance(cell, dict) else None
    if data is None and isinstance(cell, dict) and cell.get("path"):
        data = (src / cell["path"]).read_bytes()
    if data is None:
        raise DexdataError(src, "image cell holds neither bytes nor a path")
    try:
        return read_image(io.BytesIO(data))
    except (av.error.FFmpegError, ValueError) as e:
        raise ValueError(f"an image cell is not a readable image: {e}") from None


def convert_lerobot(src: str | Path, dst: str | Path, video: VideoSettings | None = None,
                    episodes: list[int] | None = None, progress: bool = True) -> ConvertReport:
    src, dst = Path(src), Path(dst)
    info = _read_info(src)
    feats: dict[str, dict[str, Any]] = info["features"]
    fps = float(info["fps"])
    rep = ConvertReport()
    cam_feats = {k: v for k, v in feats.items() if v.get("dtype") in ("video", "image")}
    for k, v in list(cam_feats.items()):
        if v.get("info", {}).get("video.is_depth_map"):
            rep.skipped_features.append(k)
            del cam_feats[k]
    cams = []
    for k, v in cam_feats.items():
        shape = v.get("shape", [])
        names = v.get("names") or ["height", "width", "channels"]
        dims = dict(zip(names, shape)) if len(names) == len(shape) else {}
        h, w = dims.get("height", shape[0] if shape else 0), dims.get("width", shape[1] if len(shape) > 1 else 0)
        cams.append(CameraSpec(camera_name(k), int(h), int(w)))
    if STATE_KEY not in feats:
        raise DexdataError(src / INFO_FILE, f"no {STATE_KEY!r} feature")
    extra_feats = [k for k, v in feats.items() if k not in cam_feats and k not in rep.skipped_features
                   and k not in (STATE_KEY, ACTION_KEY, *INDEX_FEATURES)]
    state_names = feature_names(feats[STATE_KEY])
    action_names = feature_names(feats[ACTION_KEY]) if ACTION_KEY in feats else None
    meta = DatasetMeta(
        fps=fps, cameras=cams, robot=info.get("robot_type"),
        state_dim=int(np.prod(feats[STATE_KEY].get("shape", [len(state_names or [])]))),
        action_dim=int(np.prod(feats[ACTION_KEY]["shape"])) if ACTION_KEY in feats else None,
        state_names=state_names, action_names=action_names, video=video or VideoSettings(),
        extra={"source": {"format": "lerobot", "codebase_version": info["codebase_version"], "path": str(src),
                          "video_codecs": {camera_name(k): v.get("info", {}).get("video.codec")
                                           for k, v in cam_feats.items() if v.get("dtype") == "video"}}})
    tasks = _read_tasks(src)
    ep_rows = _read_episodes(src)
    if episodes is not None:
        have = {r["episode_index"] for r in ep_rows}
        missing = sorted(set(episodes) - have)
        if missing:
            raise DexdataError(src / EPISODES_DIR, f"no episode {', '.join(map(str, missing))} "
                                                          f"(the dataset has {len(have)}: {min(have)}..{max(have)})")
        ep_rows = [r for r in ep_rows if r["episode_index"] in set(episodes)]
    data_cache: dict[Path, pa.Table] = {}
    with DexdataWriter(dst, meta) as writer, tempfile.TemporaryDirectory(prefix=".convert-", dir=dst) as tmpdir:
        for row in tqdm(ep_rows, desc="episodes", unit="ep", disable=not progress, leave=False):
            _convert_episode(src, info, row, meta, cam_feats, extra_feats, tasks, data_cache, writer, Path(tmpdir), rep)
    return rep


def _convert_episode(src: Path, info: dict[str, Any], row: dict[str, Any], meta: DatasetMeta,
                     cam_feats: dict[str, dict[str, Any]], extra_feats: list[str], tasks: dict[int, str],
                     data_cache: dict[Path, pa.Table], writer: DexdataWriter, tmpdir: Path, rep: ConvertReport) -> None:
    idx = int(row["episode_index"])
    data_path = src / info["data_path"].format(chunk_index=row[DATA_CHUNK], file_index=row[DATA_FILE])
    if data_path not in data_cache:
        data_cache.clear()  # episodes are sorted, so each data file is read once
        if not data_path.exists():
            raise DexdataError(data_path, f"missing (episode {idx})")
        data_cache[data_path] = _read_parquet(data_path)
    table = data_cache[data_path]
    ep_col = _column(table, "episode_index", data_path)
    rows = np.flatnonzero(ep_col == idx)
    if len(rows) != int(row["length"]):
        raise DexdataError(data_path, f"episode {idx} has {len(rows)} frames, meta/episodes says {row['length']}")
    rows = rows[np.argsort(_column(table, "frame_index", data_path)[rows], kind="stable")]
    sub = table.take(pa.array(rows))
    state = _column(sub, STATE_KEY, data_path).astype(np.float32).reshape(len(rows), -1)
    action = (_column(sub, ACTION_KEY, data_path).astype(np.float32).reshape(len(rows), -1)
              if ACTION_KEY in sub.column_names else None)
    task_idx = _column(sub, "task_index", data_path) if "task_index" in sub.column_names else None
    extras = {k: sub.column(k).to_pylist() for k in extra_feats if k in sub.column_names}
    n = len(rows)
    if task_idx is not None:
        unknown = sorted({int(i) for i in task_idx} - set(tasks))
        if unknown:
            raise DexdataError(src / TASKS_FILE, f"has no task {unknown[0]} (used by episode {idx})")
    streams: dict[str, tuple[Path, Iterator[np.ndarray]]] = {}  # camera -> (source file, frames)
    how: dict[str, str] = {}  # per camera: "copied" (packets kept, source codec) or "re-encoded"
    with writer.episode(name=f"ep_{idx:06d}", meta={"lerobot_episode_index": idx, "videos": how}) as ep:
        for cam in meta.cameras:
            key = next(k for k in cam_feats if camera_name(k) == cam.name)
            if cam_feats[key]["dtype"] == "image":
                cells = sub.column(key).to_pylist()
                streams[cam.name] = (data_path, (_decode_image_cell(c, src) for c in cells))
                how[cam.name] = "re-encoded"
                rep.videos_reencoded += 1
                continue
            vpath = src / info["video_path"].format(video_key=key, chunk_index=row[video_column(key, "chunk_index")],
                                                    file_index=row[video_column(key, "file_index")])
            if not vpath.exists():
                raise DexdataError(vpath, f"missing (episode {idx}, {key})")
            t0, t1 = float(row[video_column(key, "from_timestamp")]), float(row[video_column(key, "to_timestamp")])
            out = tmpdir / f"{cam.name}-{idx}.mp4"
            try:
                copied = _copy_segment(vpath, t0, t1, meta.fps, n, out)
            except (av.error.FFmpegError, ValueError):
                copied = False
            how[cam.name] = "copied" if copied else "re-encoded"
            if copied:
                ep.attach_video(cam.name, out)
                rep.videos_copied += 1
            else:
                out.unlink(missing_ok=True)
                streams[cam.name] = (vpath, _decode_segment(vpath, t0, t1, meta.fps, (cam.height, cam.width)))
                rep.videos_reencoded += 1
        for t in range(n):
            images = {}
            for name, (where, frames) in streams.items():
                try:
                    images[name] = next(frames)
                except StopIteration:
                    raise DexdataError(where, f"ends before frame {t} of episode {idx} ({name})") from None
                except (av.error.FFmpegError, OSError, ValueError) as e:
                    raise DexdataError(where, f"cannot decode frame {t} of episode {idx} ({name}): {e}") from None
            prompt = tasks[int(task_idx[t])] if task_idx is not None else ""
            ep.add_frame(images=images, state=state[t], action=action[t] if action is not None else None,
                         prompt=prompt, **{k: v[t] for k, v in extras.items()})
    rep.episodes += 1
    rep.frames += n
