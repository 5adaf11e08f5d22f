"""Write Dexdata datasets: one mp4 per camera per episode, one jsonl line per frame.

    meta = DatasetMeta(fps=10, cameras=[CameraSpec("cam_high", 224, 224), CameraSpec("cam_wrist", 224, 224)],
                       state_names=[...], non_delta_dims=[6])
    with DexdataWriter("data/pick", meta) as w:
        with w.episode(prompt="pick the cube", meta={"seed": 3}) as ep:
            for obs in rollout:
                ep.add_frame(images={"cam_high": rgb, "cam_wrist": rgb2}, state=obs.state)

Frames stream into the encoders as they arrive (nothing is buffered per episode but the jsonl lines).
An episode becomes visible to readers only when its jsonl file is renamed into place, after its
videos are complete: a crash mid-episode leaves hidden temporary files and no half episode. (When an
episode is overwritten, its old jsonl is hidden before any video is replaced, so readers see the old
episode, then none, then the new one.) The episode's record in ``episodes.jsonl`` is written just
before that rename, and a commit is idempotent: committing an episode again after a crash between the
two (as a resumed collection does) leaves one record, not two. Leftover temporary files are removed,
and repeated records of older writers merged (the last wins), the next time a writer opens the
dataset. One writer per dataset at a time (a lock file enforces it); one writer may have several
episodes open at once.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
from dataclasses import asdict
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from .episode import RESERVED_KEYS, is_media_key
from .errors import DexdataError
from .fsio import fsync_file, leftovers, link_or_copy, tmp_name, write_json_atomic, write_synced
from .index import build_cache, list_jsonl
from .meta import (DatasetMeta, append_episode_record, episode_record_lines, merge_meta, read_meta,
                   write_episode_records, write_meta)
from .paths import INDEX_CACHE, JSONL_DIR, VIDEO_DIR, video_rel
from .video import VideoEncoder, probe

LOCK_FILE = ".dexdata-write.lock"
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


def _f32_list(values: Any, what: str) -> list[float]:
    """A vector as shortest float32 decimal values (reads back bit-exact as float32)."""
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > np.finfo(np.float32).max):
        raise ValueError(f"{what} holds NaN, inf or values beyond float32: {arr.tolist()}")
    return [float(str(x)) for x in arr.astype(np.float32)]


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


class EpisodeWriter:
    """Collects one episode; committed on a clean exit of its ``with`` block, discarded on an exception."""

    def __init__(self, dataset: DexdataWriter, name: str, prompt: str | None, meta: dict[str, Any] | None):
        self.dataset = dataset
        self.name = name
        self.prompt = prompt
        self.meta = meta  # per-episode metadata; may be filled in until commit
        self._lines: list[str] = []
        self._has_action: bool | None = None
        self._state_dim: int | None = None
        self._encoders: dict[tuple[str, bool], tuple[VideoEncoder, Path, Path]] = {}
        self._attached: dict[tuple[str, bool], Path] = {}  # finished videos, moved in at commit
        self._done = self._aborted = False

    def _final_path(self, camera: str, depth: bool) -> Path:
        final = self.dataset.root / VIDEO_DIR / video_rel(camera, self.name, depth)
        final.parent.mkdir(parents=True, exist_ok=True)
        return final

    def _encoder(self, camera: str, depth: bool) -> VideoEncoder:
        slot = self._encoders.get((camera, depth))
        if slot is None:
            m = self.dataset.meta
            cam = m.camera(camera)
            final = self._final_path(camera, depth)
            tmp = tmp_name(final)
            slot = (VideoEncoder(tmp, cam.width, cam.height, m.fps, m.video if self.dataset.video is None
                                 else self.dataset.video, depth=depth), tmp, final)
            self._encoders[(camera, depth)] = slot
        return slot[0]

    def attach_video(self, camera: str, src: Path, depth: bool = False) -> None:
        """Use a finished video file (moved in at commit, not re-encoded) as this episode's view of
        ``camera``. Its frame count must equal the episode's frame count; ``add_frame`` then takes no
        image for that camera. On abort the file stays where it is."""
        if self._lines or (camera, depth) in self._encoders:
            raise DexdataError(f"episode {self.name}", "attach videos before adding frames")
        self.dataset.meta.camera(camera)
        if not Path(src).is_file():
            raise DexdataError(src, "no such video file to attach")
        self._attached[(camera, depth)] = Path(src)

    def __len__(self) -> int:
        return len(self._lines)

    def add_frame(self, images: dict[str, np.ndarray], state: Any = None, action: Any = None,
                  prompt: str | None = None, depths: dict[str, np.ndarray] | None = None, is_robot: bool = True,
                  **extra: Any) -> None:
        """Append one frame. ``images`` maps every camera name to uint8 HxWx3 RGB; ``depths`` maps each
        depth camera to float HxW metres (0 = no reading). Extra keyword values are stored verbatim."""
        m = self.dataset.meta
        t = len(self._lines)
        where = f"episode {self.name}, frame {t}"
        if self._done:
            raise DexdataError(where, "episode already closed")
        prompt = prompt if prompt is not None else self.prompt
        if not isinstance(prompt, str):
            raise DexdataError(where, "no prompt: pass prompt= to add_frame() or episode()")
        want_rgb = {c.name for c in m.cameras if (c.name, False) not in self._attached}
        if set(images) != want_rgb:
            raise DexdataError(where, f"images for {sorted(images)}, expected {sorted(want_rgb)}")
        depths = depths or {}
        want_depth = {c.name for c in m.cameras if c.depth and (c.name, True) not in self._attached}
        if set(depths) != want_depth:
            raise DexdataError(where, f"depths for {sorted(depths)}, the depth cameras are {sorted(want_depth)}")
        for k in extra:
            if k in RESERVED_KEYS or is_media_key(k):
                raise DexdataError(where, f"extra key {k!r} is reserved")
        line: dict[str, Any] = {}
        rgb: dict[str, np.ndarray] = {}
        dep: dict[str, np.ndarray] = {}
        try:  # check everything before any encoder sees the frame, so a refused frame leaves no trace
            for cam in m.cameras:
                if cam.name in images:
                    rgb[cam.name] = img = np.asarray(images[cam.name])
                    if img.shape != (cam.height, cam.width, 3) or img.dtype != np.uint8:
                        raise ValueError(f"image of {cam.name} is {img.dtype}{list(img.shape)}, expected "
                                         f"uint8{[cam.height, cam.width, 3]}")
                line[cam.key] = {"type": "video", "url": video_rel(cam.name, self.name), "frame_idx": t}
                if cam.name in depths:
                    d = np.asarray(depths[cam.name], dtype=np.float64)
                    if d.shape != (cam.height, cam.width):
                        raise ValueError(f"depth of {cam.name} is {list(d.shape)}, expected "
                                         f"{[cam.height, cam.width]}")
                    if not np.all(np.isfinite(d)) or d.min(initial=0) < 0:
                        raise ValueError(f"depth of {cam.name} holds negative, NaN or inf values")
                    dep[cam.name] = np.clip(np.rint(d * cam.depth_scale), 0, 65535).astype(np.uint16)
            for cam in m.cameras:
                if cam.depth:
                    line[cam.depth_key] = {"type": "video", "url": video_rel(cam.name, self.name, True),
                                           "frame_idx": t}
            if state is not None:
                line["state"] = _f32_list(state, "state")
                if m.state_dim is not None and len(line["state"]) != m.state_dim:
                    raise ValueError(f"state has {len(line['state'])} values, the dataset's state_dim is {m.state_dim}")
            elif is_robot:
                raise ValueError("robot frames need a state")
            n_state = len(line.get("state", []))
            if self._state_dim is not None and n_state != self._state_dim:
                raise ValueError(f"state has {n_state} values, earlier frames of the episode have {self._state_dim}")
            if action is not None:
                line["action"] = _f32_list(action, "action")
                if m.action_dim is not None and len(line["action"]) != m.action_dim:
                    raise ValueError(f"action has {len(line['action'])} values, the dataset's action_dim is "
                                     f"{m.action_dim}")
            if self._has_action is not None and self._has_action != (action is not None):
                raise ValueError("either every frame of an episode has an action or none has")
            line["prompt"] = prompt
            line["is_robot"] = bool(is_robot)
            line.update(_jsonable(extra))
            text = json.dumps(line, separators=(",", ":"), allow_nan=False)
        except (ValueError, TypeError) as e:
            raise DexdataError(where, str(e)) from None
        try:
            for name, img in rgb.items():
                self._encoder(name, False).write(img)
            for name, q in dep.items():
                self._encoder(name, True).write(q)
        except BaseException:
            self.abort()  # an encoder failed part-way through the frame: the episode cannot be kept
            raise
        self._has_action = action is not None
        self._state_dim = n_state
        self._lines.append(text)

    def commit(self) -> None:
        if self._aborted:
            raise DexdataError(f"episode {self.name}", "was discarded after an error; nothing was written")
        if self._done:
            return
        if not self._lines:
            self.abort()
            raise DexdataError(f"episode {self.name}", "no frames were added")
        ds = self.dataset
        jsonl = ds.root / JSONL_DIR / f"{self.name}.jsonl"
        staged: list[tuple[Path, Path]] = []  # (temporary file, final place)
        staged_jsonl = tmp_name(jsonl)
        try:
            if jsonl.exists() and not ds.overwrite_episodes:
                raise DexdataError(jsonl, "episode exists (overwrite_episodes=False)")
            for enc, tmp, final in self._encoders.values():
                enc.close()
                fsync_file(tmp)
                staged.append((tmp, final))
            for (camera, depth), src in self._attached.items():
                n = probe(src)["frames"]
                if n != len(self._lines):
                    raise DexdataError(f"episode {self.name}", f"the attached video of {camera} has {n} frames, "
                                                               f"the episode {len(self._lines)}")
                final = self._final_path(camera, depth)
                tmp = tmp_name(final)
                link_or_copy(src, tmp)
                staged.append((tmp, final))
            jsonl.parent.mkdir(parents=True, exist_ok=True)
            write_synced(staged_jsonl, "\n".join(self._lines) + "\n")
        except BaseException:
            for tmp in [t for t, _ in staged] + [staged_jsonl]:
                tmp.unlink(missing_ok=True)
            self.abort()
            raise
        if jsonl.exists():  # overwrite: hide the old episode before any of its videos is replaced
            os.replace(jsonl, tmp_name(jsonl))
        for tmp, final in staged:
            os.replace(tmp, final)
        ds._episode_committing(self.name, _jsonable(self.meta) if self.meta else None, bool(self._has_action))
        os.replace(staged_jsonl, jsonl)  # the commit point: from here readers see the episode
        for src in self._attached.values():
            src.unlink(missing_ok=True)
        for old in jsonl.parent.glob(f".{jsonl.name}.tmp-*"):
            old.unlink(missing_ok=True)
        self._done = True
        ds._open.discard(self.name)

    def abort(self) -> None:
        for enc, tmp, _final in self._encoders.values():
            enc.abort()
            tmp.unlink(missing_ok=True)
        self._done = self._aborted = True
        self.dataset._open.discard(self.name)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


class DexdataWriter:
    """Create a dataset, or append episodes to one whose metadata agrees with ``meta``."""

    def __init__(self, root: str | Path, meta: DatasetMeta, overwrite_episodes: bool = False):
        self.root = Path(root)
        self.overwrite_episodes = overwrite_episodes
        if self.root.exists() and not self.root.is_dir():
            raise DexdataError(self.root, "exists and is not a folder")
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / JSONL_DIR).mkdir(exist_ok=True)
        (self.root / VIDEO_DIR).mkdir(exist_ok=True)
        self._lock_fd: int | None = os.open(self.root / LOCK_FILE, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock_fd)
            self._lock_fd = None
            raise DexdataError(self.root, "another writer has this dataset open") from None
        try:
            existing = read_meta(self.root)
            # the settings new episodes are encoded with, where they differ from the dataset's record
            self.video = None
            if existing is not None:
                merged = merge_meta(existing, meta, str(self.root / "meta.json"))
                if meta.video != existing.video:
                    self.video = meta.video
                meta = merged
            elif list_jsonl(self.root):
                raise DexdataError(self.root, "holds episodes but no meta.json; refusing to mix in new ones")
            self.meta = meta
            for path in leftovers(self.root):  # we hold the lock, so no writer owns these
                path.unlink()
            lines = episode_record_lines(self.root)
            self._records = {name: rec for _i, name, rec in lines}  # what episodes.jsonl holds, one per episode
            if len(self._records) < len(lines):  # an older writer recorded an episode twice: keep the last
                write_episode_records(self.root, self._records)
            write_meta(self.root, self.meta)
        except BaseException:
            self._unlock()
            raise
        self._open: set[str] = set()
        self.episodes_written: list[str] = []

    def next_name(self) -> str:
        taken = {p[: -len(".jsonl")] for p in list_jsonl(self.root)} | self._open
        n = 1 + max((int(m.group(1)) for s in taken if (m := re.fullmatch(r"ep_(\d+)", s))), default=0)
        return f"ep_{n:06d}"

    def episode(self, name: str | None = None, prompt: str | None = None,
                meta: dict[str, Any] | None = None) -> EpisodeWriter:
        """Start an episode (named ``ep_NNNNNN`` in order unless ``name`` is given)."""
        if self._lock_fd is None:
            raise DexdataError(self.root, "the writer is closed")
        name = name or self.next_name()
        if not _NAME_RE.match(name):
            raise DexdataError(name, "episode names use letters, digits, '_', '.' and '-' and do not start with '.'")
        if name in self._open:
            raise DexdataError(name, "an episode of this name is already open")
        if (self.root / JSONL_DIR / f"{name}.jsonl").exists() and not self.overwrite_episodes:
            raise DexdataError(self.root / JSONL_DIR / f"{name}.jsonl", "episode exists (overwrite_episodes=False)")
        self._open.add(name)
        return EpisodeWriter(self, name, prompt, meta)

    def _episode_committing(self, name: str, meta: dict[str, Any] | None, has_action: bool) -> None:
        """Record the episode in episodes.jsonl (before its jsonl is renamed into place: a visible episode
        always has its record). Idempotent: a crash after this and before the rename leaves the record of
        an episode nobody sees, and committing that episode again (a resumed collection) keeps one record."""
        record = dict(meta or {})
        record["action_source"] = "stored" if has_action else "next_state"
        if self.video is not None:
            record["video"] = asdict(self.video)
        record = json.loads(json.dumps(record))  # as it reads back (tuples are lists, keys strings)
        if name not in self._records:
            append_episode_record(self.root, name, record)
            self._records[name] = record
        elif self._records[name] != record:  # an overwrite: replace the old record, do not add a second
            records = {n: r for n, r in self._records.items() if n != name}
            records[name] = record
            write_episode_records(self.root, records)
            self._records = records
        self.meta.episodes[name] = record
        self.episodes_written.append(name)

    def _unlock(self) -> None:
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    def close(self) -> None:
        """Write a fresh index cache and release the dataset."""
        if self._lock_fd is None:
            return
        try:
            write_json_atomic(self.root / JSONL_DIR / INDEX_CACHE, build_cache(self.root, self.meta.to_json()))
        finally:
            self._unlock()

    def __enter__(self) -> DexdataWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
