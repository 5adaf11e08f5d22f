"""The names of LeRobot's v3.0 on-disk layout, one definition for the converter (``lerobot.py``, LeRobot ->
Dexdata) and the exporter (``lerobot_export.py``, Dexdata -> LeRobot).

    meta/info.json                               codebase_version "v3.0", fps, features, path templates
    meta/stats.json                              per feature: min, max, mean, std, count, q01 .. q99
    meta/tasks.parquet                           task_index int64; the task string as the pandas index
    meta/episodes/chunk-XXX/file-XXX.parquet     one row per episode: length, data file, per video key the file
                                                 and the [from_timestamp, to_timestamp) segment in it, stats
    data/chunk-XXX/file-XXX.parquet              one row per frame (no video columns)
    videos/<key>/chunk-XXX/file-XXX.mp4          one camera's episodes back to back

Files are numbered ``file-000``, ``file-001``, ... inside a chunk of at most ``CHUNKS_SIZE`` files.
"""

from __future__ import annotations

from typing import Any

CODEBASE_VERSION = "v3.0"
INFO_FILE = "meta/info.json"
STATS_FILE = "meta/stats.json"
TASKS_FILE = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_MB = 100  # LeRobot's default sizes: a new data / video file starts beyond them
VIDEO_FILE_MB = 200

INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
STATE_KEY = "observation.state"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."
TASK_COLUMN = "__index_level_0__"  # tasks.parquet: the pandas index column, holding the task strings
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # stats.json's q01, q10, q50, q90, q99

# meta/episodes columns
DATA_CHUNK = "data/chunk_index"
DATA_FILE = "data/file_index"
EPISODES_CHUNK = "meta/episodes/chunk_index"
EPISODES_FILE = "meta/episodes/file_index"


def camera_key(name: str) -> str:
    """The feature key of a camera: ``cam_high`` -> ``observation.images.cam_high``."""
    return IMAGE_PREFIX + name


def camera_name(key: str) -> str:
    return key.removeprefix(IMAGE_PREFIX)


def video_column(key: str, field: str) -> str:
    """A meta/episodes column of a video key: ``field`` is chunk_index, file_index, from_timestamp or to_timestamp."""
    return f"videos/{key}/{field}"


def stats_column(key: str, stat: str) -> str:
    return f"stats/{key}/{stat}"


def quantile_name(q: float) -> str:
    return f"q{round(q * 100):02d}"


def next_file(chunk: int, file: int) -> tuple[int, int]:
    """The (chunk, file) numbers after ``(chunk, file)``."""
    return (chunk + 1, 0) if file + 1 >= CHUNKS_SIZE else (chunk, file + 1)


def feature_names(feature: dict[str, Any]) -> list[str] | None:
    """A feature's per-value names (a list, or ``{"motors": [...]}`` in some datasets); None without them."""
    names = feature.get("names")
    if isinstance(names, dict):
        names = [n for v in names.values() for n in (v if isinstance(v, list) else [v])]
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return names
    return None
