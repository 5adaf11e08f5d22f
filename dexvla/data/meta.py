"""Dataset-level metadata of a Dexdata dataset: ``<dataset>/meta.json``.

``meta.json`` is the durable record of what the writer knew (fps, robot, cameras, state/action names,
non-delta and periodic dims, video settings, and in ``action_meaning`` what the stored actions are:
:mod:`dexvla.data.meaning`). Its schema is published as ``dexvla/data/meta.schema.json`` (``dexvla data
schema`` prints it; the README lists every field); every error in a meta.json names the field at fault and
the form it takes. Per-episode metadata (scene, task, seed, where the actions came from) goes to
``episodes.jsonl``, one record per episode: committing a new episode appends its record, so a commit costs
O(1) however large the dataset; committing an episode that already has one (an overwrite, or a commit redone
after a crash between its record and its jsonl) replaces the file atomically, and only if the record changed.
Readers keep the last record of a name (files of older writers may repeat one); ``dexvla data validate``
reports repeats and the next writer removes them.
``jsonl/index_cache.json`` copies meta.json under ``meta_data`` together with the frame counts, so
Dexbotic-style readers find it there; the cache can be deleted at any time and is rebuilt from
``meta.json`` and the jsonl files.

Datasets written by other tools may lack ``meta.json``; :func:`infer_meta` then derives what can be
derived from the first line of the first episode (camera keys, dims), and ``dexvla data init`` writes one.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .errors import DexdataError
from .fsio import BadLine, append_line, read_jsonl, write_atomic, write_json_atomic
from .imagesize import ImageSize
from .meaning import ACTION_MEANINGS, DEFAULT_MEANING

META_FILE = "meta.json"
SCHEMA_FILE = Path(__file__).with_name("meta.schema.json")  # the JSON Schema of meta.json (``dexvla data schema``)
EPISODES_FILE = "episodes.jsonl"
FORMAT_VERSION = 1
RGB_CODECS = ("h264", "h264-lossless", "hevc", "av1")


# The form of each field, as errors name it (meta.schema.json says the same; tests/dexvla/data/test_meta_schema.py
# holds the two together).
CAMERA_FIELDS = {"name": "a string, the view's name", "height": "an integer, pixels", "width": "an integer, pixels",
                 "key": "'images_N', its jsonl key (default: the next free one)", "depth": "true or false",
                 "depth_scale": "a number > 0, stored uint16 per metre"}
CAMERA_REQUIRED = ("name", "height", "width")
VIDEO_FIELDS = {"codec": f"one of {', '.join(RGB_CODECS)}", "crf": "an integer 0..63", "gop": "an integer >= 1",
                "preset": "an x264 preset name", "bframes": "an integer >= 0", "fast_decode": "true or false"}
CAMERA_EXAMPLE = '{"name": "front", "height": 224, "width": 224}'


@dataclass(frozen=True)
class VideoSettings:
    """How RGB views are encoded. Depth views are always lossless FFV1 (16-bit grey)."""

    codec: str = "h264"  # h264 (libx264, yuv420p) | h264-lossless (libx264rgb, crf 0) | hevc | av1
    crf: int = 20
    gop: int = 8  # keyframe interval: smaller = faster random access, larger files
    preset: str = "veryfast"
    bframes: int = 0  # B-frames delay a random frame by the reordering depth: ~1.5x slower access, ~1% smaller
    fast_decode: bool = True  # x264/x265 "fastdecode" tune: ~1.7x faster decoding for ~10% more bytes

    def __post_init__(self) -> None:
        if self.codec not in RGB_CODECS:
            raise DexdataError("video settings", f"codec {self.codec!r} is not one of {', '.join(RGB_CODECS)}")
        if self.gop < 1:
            raise DexdataError("video settings", f"gop must be >= 1, got {self.gop}")
        if self.bframes < 0:
            raise DexdataError("video settings", f"bframes must be >= 0, got {self.bframes}")
        if not 0 <= self.crf <= 63:
            raise DexdataError("video settings", f"crf must be in 0..63, got {self.crf}")


@dataclass(frozen=True)
class CameraSpec:
    """One camera view. ``key`` is the jsonl key of its image entry (``images_1``, ...)."""

    name: str
    height: int
    width: int
    key: str = ""
    depth: bool = False  # a depth view is recorded beside the RGB view (key ``depths_N``)
    depth_scale: float = 1000.0  # stored uint16 value = metres * depth_scale (mm by default)

    @property
    def depth_key(self) -> str:
        return self.key.replace("images_", "depths_", 1)

    @property
    def size(self) -> ImageSize:
        return ImageSize(height=self.height, width=self.width)


@dataclass
class DatasetMeta:
    fps: float
    cameras: list[CameraSpec]
    state_dim: int | None = None
    action_dim: int | None = None
    state_names: list[str] | None = None
    action_names: list[str] | None = None
    robot: str | None = None
    non_delta_dims: list[int] = field(default_factory=list)  # dims kept absolute by delta transforms (grippers)
    periodic_dims: list[int] = field(default_factory=list)  # angle dims whose differences wrap
    periodic_range: float = 2 * math.pi
    action_meaning: str = DEFAULT_MEANING  # what the stored actions are: dexvla.data.meaning.ACTION_MEANINGS
    video: VideoSettings = field(default_factory=VideoSettings)
    episodes: dict[str, dict[str, Any]] = field(default_factory=dict)  # from episodes.jsonl: scene, task, seed...
    extra: dict[str, Any] = field(default_factory=dict)  # anything else; preserved
    inferred: bool = False  # True when no meta.json exists and this was derived from the data

    def __post_init__(self) -> None:
        if "action_meaning" in self.extra:  # given among the extras (meta.json's own key): it is a field
            self.extra = dict(self.extra)
            self.action_meaning = self.extra.pop("action_meaning")
        self.cameras = assign_camera_keys(self.cameras)
        if self.state_names is not None and self.state_dim is None:
            self.state_dim = len(self.state_names)
        if self.action_names is not None and self.action_dim is None:
            self.action_dim = len(self.action_names)
        if self.action_dim is None and self.state_dim is not None:
            self.action_dim = self.state_dim
        check_meta(self, META_FILE)

    def camera(self, name_or_key: str) -> CameraSpec:
        for cam in self.cameras:
            if name_or_key in (cam.name, cam.key):
                return cam
        raise DexdataError(META_FILE, f"no camera {name_or_key!r}; cameras are {[c.name for c in self.cameras]}")

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"format": "dexdata", "version": FORMAT_VERSION}
        for k, v in asdict(self).items():
            if k in ("extra", "inferred", "episodes"):
                continue
            out[k] = v
        out.update(self.extra)
        return out

    @classmethod
    def from_json(cls, data: Any, where: str = META_FILE) -> DatasetMeta:
        if not isinstance(data, dict):
            raise DexdataError(where, "must hold a JSON object")
        data = dict(data)
        data.pop("format", None)
        version = data.pop("version", FORMAT_VERSION)
        if version != FORMAT_VERSION:
            raise DexdataError(where, f"format version {version} is not supported (this reader knows {FORMAT_VERSION})")
        known = {f for f in cls.__dataclass_fields__ if f not in ("extra", "inferred", "episodes")}
        kwargs = {k: data.pop(k) for k in list(data) if k in known}
        if "fps" not in kwargs:
            raise DexdataError(where, "missing 'fps' (a number > 0: frames per second)")
        cams = kwargs.get("cameras", [])
        if not isinstance(cams, list):
            raise DexdataError(where, f"cameras must be a list of objects such as {CAMERA_EXAMPLE}")
        kwargs["cameras"] = [CameraSpec(**_fields(c, f"cameras[{i}]", "a camera", CAMERA_FIELDS, CAMERA_REQUIRED,
                                                  where, CAMERA_EXAMPLE)) for i, c in enumerate(cams)]
        if "video" in kwargs:
            kwargs["video"] = VideoSettings(**_fields(kwargs["video"], "video", "the video settings", VIDEO_FIELDS, (),
                                                      where, '{"codec": "h264", "crf": 20, "gop": 8}'))
        try:
            return cls(**kwargs, extra=data)
        except DexdataError as e:  # from check_meta or the video settings: name the file it came from
            raise DexdataError(where, e.message) from None


def _fields(obj: Any, label: str, what: str, forms: dict[str, str], required: tuple[str, ...], where: str,
            example: str) -> dict[str, Any]:
    """``obj`` as keyword arguments of one of meta.json's objects: an object with known fields only and every
    required one; DexdataError naming the field and its form otherwise."""
    if not isinstance(obj, dict):
        raise DexdataError(where, f"{label} must be an object such as {example}, got {json.dumps(obj)[:60]}")
    unknown = [k for k in obj if k not in forms]
    if unknown:
        raise DexdataError(where, f"{label}: unknown field {unknown[0]!r}; the fields of {what} are {', '.join(forms)} "
                                  f"(e.g. {example})")
    missing = [k for k in required if k not in obj]
    if missing:
        raise DexdataError(where, f"{label}: missing {missing[0]!r} ({forms[missing[0]]}), e.g. {example}")
    for k, v in obj.items():
        if not _has_form(k, v):
            raise DexdataError(where, f"{label}.{k} must be {forms[k]}, got {json.dumps(v)[:60]}")
    return obj


def _has_form(field_name: str, value: Any) -> bool:
    """The JSON type check of a camera or video field (the ranges are checked by the dataclasses)."""
    if field_name in ("height", "width", "crf", "gop", "bframes"):
        return isinstance(value, int) and not isinstance(value, bool)
    if field_name in ("depth", "fast_decode"):
        return isinstance(value, bool)
    if field_name == "depth_scale":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, str)


def assign_camera_keys(cameras: list[CameraSpec]) -> list[CameraSpec]:
    """Give each camera without a key the next free ``images_N`` key, in order."""
    out = []
    used = {c.key for c in cameras if c.key}
    n = 1
    for cam in cameras:
        if not cam.key:
            while f"images_{n}" in used:
                n += 1
            cam = CameraSpec(**{**asdict(cam), "key": f"images_{n}"})
            used.add(cam.key)
        out.append(cam)
    return out


def check_meta(meta: DatasetMeta, where: str) -> None:
    """Raise DexdataError on metadata that contradicts itself."""
    fps = meta.fps
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < 1e6:
        raise DexdataError(where, f"fps must be a positive number, got {str(fps)[:40]}")
    for label, dim in (("state_dim", meta.state_dim), ("action_dim", meta.action_dim)):
        if dim is not None and (isinstance(dim, bool) or not isinstance(dim, int) or dim < 0):
            raise DexdataError(where, f"{label} must be a non-negative integer, got {dim!r}")
    names = [c.name for c in meta.cameras]
    keys = [c.key for c in meta.cameras]
    for label, vals in (("camera name", names), ("camera key", keys)):
        dup = {v for v in vals if vals.count(v) > 1}
        if dup:
            raise DexdataError(where, f"duplicate {label} {sorted(dup)[0]!r}")
    for cam in meta.cameras:
        if not isinstance(cam.name, str) or not cam.name or "/" in cam.name or cam.name.startswith("."):
            raise DexdataError(where, f"bad camera name {cam.name!r}")
        if cam.name.endswith("_depth"):  # video/<name>_depth/ holds the depth view of camera <name>
            raise DexdataError(where, f"camera name {cam.name!r}: names may not end in '_depth'")
        if not cam.key.startswith("images_"):
            raise DexdataError(where, f"camera {cam.name!r}: key must start with 'images_', got {cam.key!r}")
        if not (isinstance(cam.height, int) and isinstance(cam.width, int) and cam.height > 0 and cam.width > 0):
            raise DexdataError(where, f"camera {cam.name!r}: bad resolution {cam.width}x{cam.height}")
        if cam.depth and not cam.depth_scale > 0:
            raise DexdataError(where, f"camera {cam.name!r}: depth_scale must be > 0")
    for label, names_, dim in (("state", meta.state_names, meta.state_dim),
                               ("action", meta.action_names, meta.action_dim)):
        if names_ is not None and not (isinstance(names_, list) and all(isinstance(n, str) for n in names_)):
            raise DexdataError(where, f"{label}_names must be a list of strings")
        if names_ is not None and dim is not None and len(names_) != dim:
            raise DexdataError(where, f"{label}_names has {len(names_)} names but {label}_dim is {dim}")
    for label, dims in (("non_delta_dims", meta.non_delta_dims), ("periodic_dims", meta.periodic_dims)):
        if not isinstance(dims, list):
            raise DexdataError(where, f"{label} must be a list of action dims (integers), got {json.dumps(dims)[:60]}")
        for d in dims:
            if not isinstance(d, int) or d < 0 or (meta.action_dim is not None and d >= meta.action_dim):
                raise DexdataError(where, f"{label} holds {d!r}, outside the action's {meta.action_dim} dims")
    if set(meta.non_delta_dims) & set(meta.periodic_dims):
        raise DexdataError(where, "a dim cannot be both non-delta and periodic")
    if isinstance(meta.periodic_range, bool) or not isinstance(meta.periodic_range, (int, float)) \
            or not meta.periodic_range > 0:
        raise DexdataError(where, "periodic_range must be a number > 0")
    if meta.robot is not None and not isinstance(meta.robot, str):
        raise DexdataError(where, f"robot must be a string, got {meta.robot!r}")
    if meta.action_meaning not in ACTION_MEANINGS:
        raise DexdataError(where, f"action_meaning must be one of {', '.join(ACTION_MEANINGS)} (what the stored "
                                  f"actions are), got {meta.action_meaning!r}")


def read_meta(root: Path) -> DatasetMeta | None:
    """The dataset's meta.json (with per-episode records from episodes.jsonl), or None if it has none."""
    path = Path(root) / META_FILE
    if not path.exists():
        return None
    meta = DatasetMeta.from_json(read_json(path, "metadata"), str(path))
    meta.episodes = read_episode_records(root)
    return meta


def episode_record_lines(root: Path) -> list[tuple[int, str, dict[str, Any]]]:
    """Every record of episodes.jsonl in file order, as (line number, episode name, record without its
    ``episode`` key). A torn last line (a crash while appending) is skipped; a bad line elsewhere is an error."""
    path = Path(root) / EPISODES_FILE
    if not path.exists():
        return []
    try:
        values = read_jsonl(path)
    except BadLine as e:
        raise DexdataError(path, "episode record is not valid JSON", e.line) from None
    except OSError as e:
        raise DexdataError(path, f"cannot read: {e.strerror or e}") from None
    out = []
    for i, rec in values:
        if not isinstance(rec, dict) or not isinstance(rec.get("episode"), str):
            raise DexdataError(path, "episode record must be an object with a string 'episode'", i)
        out.append((i, rec.pop("episode"), rec))
    return out


def read_episode_records(root: Path) -> dict[str, dict[str, Any]]:
    """Per-episode records from episodes.jsonl, name -> record, one per episode: where a name is recorded
    more than once (by an older writer), its last record. Torn last line and bad lines: as
    :func:`episode_record_lines`."""
    return {name: rec for _i, name, rec in episode_record_lines(root)}


def duplicate_episode_records(root: Path) -> list[tuple[int, str, int]]:
    """(line, episode name, line of its first record) for every record of a name recorded on an earlier line."""
    first: dict[str, int] = {}
    out = []
    for i, name, _rec in episode_record_lines(root):
        if name in first:
            out.append((i, name, first[name]))
        else:
            first[name] = i
    return out


def _record_line(name: str, record: dict[str, Any]) -> str:
    return json.dumps({"episode": name, **record}, separators=(",", ":"))


def append_episode_record(root: Path, name: str, record: dict[str, Any]) -> None:
    append_line(Path(root) / EPISODES_FILE, _record_line(name, record))


def write_episode_records(root: Path, records: dict[str, dict[str, Any]]) -> None:
    """Replace episodes.jsonl (atomically) with one record per episode of ``records``, in its order."""
    write_atomic(Path(root) / EPISODES_FILE, "".join(_record_line(n, r) + "\n" for n, r in records.items()))


def read_json(path: Path, what: str) -> Any:
    """A JSON file's content; any reason it cannot be read becomes a DexdataError naming the file."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DexdataError(path, f"{what} is not valid JSON: {e}") from None
    except RecursionError:
        raise DexdataError(path, f"{what} is not valid JSON: nested too deeply") from None
    except OSError as e:
        raise DexdataError(path, f"cannot read: {e.strerror or e}") from None


def write_meta(root: Path, meta: DatasetMeta) -> None:
    write_json_atomic(Path(root) / META_FILE, meta.to_json())


def merge_meta(old: DatasetMeta, new: DatasetMeta, where: str = META_FILE) -> DatasetMeta:
    """The metadata of a dataset that ``new`` appends to: what the two share must agree; what only one of
    them sets is kept; the dataset's own video settings stay (episodes record theirs where they differ)."""
    for attr in ("fps", "cameras", "non_delta_dims", "periodic_dims", "periodic_range", "action_meaning"):
        if getattr(old, attr) != getattr(new, attr):
            raise DexdataError(where, f"the dataset's {attr} is {getattr(old, attr)!r}, the writer's "
                                      f"{getattr(new, attr)!r}")
    merged = {}
    for attr in ("state_dim", "action_dim", "state_names", "action_names", "robot"):
        a, b = getattr(old, attr), getattr(new, attr)
        if a is not None and b is not None and a != b:
            raise DexdataError(where, f"the dataset's {attr} is {a!r}, the writer's {b!r}")
        merged[attr] = a if a is not None else b
    return DatasetMeta(fps=old.fps, cameras=old.cameras, non_delta_dims=old.non_delta_dims,
                       periodic_dims=old.periodic_dims, periodic_range=old.periodic_range,
                       action_meaning=old.action_meaning, video=old.video,
                       episodes=old.episodes, extra={**old.extra, **new.extra}, **merged)
