"""Video I/O on PyAV: a streaming encoder, a random-access decoder and a per-process decoder cache.

RGB views are H.264 (libx264, yuv420p) by default with a configurable keyframe interval; depth views
are FFV1 with 16-bit grey pixels, which is lossless and intra-only (every frame is a keyframe).

The decoder demuxes a file's packet table once (no decoding) to map frame index -> presentation
timestamp and keyframe, then serves any frame by seeking to the keyframe before it and decoding
forward; a request after the last decoded frame in the same group of pictures decodes forward without
seeking, so ordered access (a chunk of frames, a sequential scan) costs one decode per frame.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

import av
import numpy as np

from .imagesize import ImageSize
from .meta import VideoSettings

DEPTH_PIX_FMT = "gray16le"


def _rate(fps: float) -> Fraction:
    return Fraction(fps).limit_denominator(1001)


def frame_array(frame: av.VideoFrame, size: ImageSize | None = None) -> np.ndarray:
    """A decoded frame as uint8 HxWx3 RGB (uint16 HxW for grey-16), resized to ``size`` (an ImageSize, or a
    plain (height, width) pair).

    Conversions run on one thread: swscale's thread pool, like the decoders', does not survive fork."""
    kw: dict = {"threads": 1}
    if size is not None:
        size = ImageSize(*size)  # a plain (height, width) pair too
        if size.height != frame.height or size.width != frame.width:
            kw.update(height=size.height, width=size.width)
    if frame.format.name in (DEPTH_PIX_FMT, "gray16be"):
        if "height" in kw:
            kw["interpolation"] = "POINT"
        return frame.to_ndarray(format=DEPTH_PIX_FMT, **kw)
    if "height" in kw:
        kw["interpolation"] = "BILINEAR"
    return frame.to_ndarray(format="rgb24", **kw)


def read_image(source: Path | BinaryIO, size: ImageSize | None = None) -> np.ndarray:
    """A still image (PNG, JPEG, ... through FFmpeg's decoders; a path or a binary file object) as uint8
    HxWx3; ValueError if it holds none."""
    with av.open(str(source) if isinstance(source, (str, Path)) else source) as c:
        if not c.streams.video:
            raise ValueError("holds no picture")
        for frame in c.decode(video=0):
            return frame_array(frame, size)
    raise ValueError("holds no picture")


class VideoEncoder:
    """Encode frames one at a time into ``path`` (an .mp4). Use as a context manager or call close()."""

    def __init__(self, path: Path, width: int, height: int, fps: float, settings: VideoSettings = VideoSettings(),
                 depth: bool = False):
        self.path = Path(path)
        self.width, self.height, self.depth = width, height, depth
        self.frames = 0
        self._container = av.open(str(self.path), "w", format="mp4")
        try:
            if depth:
                stream = self._container.add_stream("ffv1", rate=_rate(fps))
                stream.pix_fmt = DEPTH_PIX_FMT
                self._in_fmt = DEPTH_PIX_FMT
            else:
                stream = self._add_rgb_stream(_rate(fps), settings, width, height)
                self._in_fmt = "rgb24"
            stream.width, stream.height = width, height
        except Exception:
            self._container.close()
            raise
        self._stream = stream

    def _add_rgb_stream(self, rate: Fraction, s: VideoSettings, width: int, height: int) -> av.VideoStream:
        odd = width % 2 or height % 2  # 4:2:0 needs even sizes; odd ones get 4:4:4
        if s.codec in ("h264", "h264-lossless"):
            lossless = s.codec == "h264-lossless"
            stream = self._container.add_stream("libx264rgb" if lossless else "libx264", rate=rate)
            stream.pix_fmt = "rgb24" if lossless else ("yuv444p" if odd else "yuv420p")
            tune = {"tune": "fastdecode"} if s.fast_decode and not lossless else {}  # CABAC matters when lossless
            stream.options = {"crf": "0" if lossless else str(s.crf), "preset": s.preset, "g": str(s.gop),
                              "bf": str(s.bframes), **tune}
        elif s.codec == "hevc":
            stream = self._container.add_stream("libx265", rate=rate)
            stream.pix_fmt = "yuv444p" if odd else "yuv420p"
            tune = {"tune": "fastdecode"} if s.fast_decode else {}
            stream.options = {"crf": str(s.crf), "preset": s.preset, **tune,
                              "x265-params": f"keyint={s.gop}:min-keyint={s.gop}:bframes={s.bframes}:log-level=error"}
        else:  # av1
            os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints a banner per encoder otherwise
            stream = self._container.add_stream("libsvtav1", rate=rate)
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": str(s.crf), "g": str(s.gop), "preset": "8",
                              "svtav1-params": f"fast-decode={int(s.fast_decode)}"}
        return stream

    def write(self, frame: np.ndarray) -> None:
        """Append one frame: uint8 HxWx3 RGB, or uint16 HxW for a depth video."""
        want = (self.height, self.width) if self.depth else (self.height, self.width, 3)
        dtype = np.uint16 if self.depth else np.uint8
        if frame.shape != want or frame.dtype != dtype:
            raise ValueError(f"{self.path.name}: frame {self.frames} is {frame.dtype}{list(frame.shape)}, "
                             f"expected {np.dtype(dtype)}{list(want)}")
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format=self._in_fmt)
        if self._stream.pix_fmt != self._in_fmt:  # convert here, single-threaded (see frame_array)
            vf = vf.reformat(format=self._stream.pix_fmt, threads=1)
        vf.pts = self.frames
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._container is None:
            return
        try:
            for packet in self._stream.encode():
                self._container.mux(packet)
        finally:
            self._container.close()
            self._container = None

    def abort(self) -> None:
        """Close without flushing (the file is discarded by the caller)."""
        if self._container is not None:
            try:
                self._container.close()
            except (av.error.FFmpegError, OSError):  # the container may be half-written; it is deleted anyway
                pass
            self._container = None

    def __enter__(self) -> VideoEncoder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


FrameTable = tuple[np.ndarray, np.ndarray]  # per frame (presentation order): pts, pts of its keyframe


def _scan(container: av.container.InputContainer, stream: av.VideoStream) -> FrameTable:
    """Demux (no decoding) to map frame index -> pts and the keyframe each frame decodes from."""
    pts, key = [], []
    for packet in container.demux(stream):
        if packet.pts is not None and packet.size:
            pts.append(packet.pts)
            key.append(packet.is_keyframe)
    order = np.argsort(pts, kind="stable")
    pts_arr = np.asarray(pts, dtype=np.int64)[order]
    keys = np.asarray(key, dtype=bool)[order]
    if not len(keys):
        return pts_arr, pts_arr
    keys[0] = True  # a stream always decodes from its first packet
    key_idx = np.maximum.accumulate(np.where(keys, np.arange(len(keys)), 0))
    return pts_arr, pts_arr[key_idx]


class VideoDecoder:
    """Random access to the frames of one video file.

    Frame ``i`` is the i-th frame in presentation order. Not thread-safe: :class:`DecoderCache`
    serialises access per decoder.
    """

    def __init__(self, path: Path, table: FrameTable | None = None):
        """``table``: the file's (pts, keyframe pts) per frame from an earlier :attr:`table`, which saves
        demuxing the whole file again."""
        self.path = Path(path)
        self._container = av.open(str(self.path), "r")
        try:
            if not self._container.streams.video:
                raise ValueError("holds no video stream")
            self._stream = self._container.streams.video[0]
            # One decoding thread: FFmpeg's thread pools do not survive fork (freeing an inherited
            # threaded codec context in a DataLoader worker hangs), and parallelism comes from workers.
            self._stream.codec_context.thread_count = 1
            self._pts, self._key_pts = table if table is not None else _scan(self._container, self._stream)
            self._frames = None
            self._last_pts: int | None = None  # None: the next access seeks
        except Exception:
            self._container.close()
            raise

    @property
    def table(self) -> FrameTable:
        return self._pts, self._key_pts

    @property
    def codec(self) -> str:
        return self._stream.codec_context.name

    @property
    def pix_fmt(self) -> str:
        return self._stream.codec_context.pix_fmt or ""

    @property
    def width(self) -> int:
        return self._stream.codec_context.width

    @property
    def height(self) -> int:
        return self._stream.codec_context.height

    def __len__(self) -> int:
        return len(self._pts)

    @property
    def closed(self) -> bool:
        return self._container is None

    def _seek(self, pts: int) -> None:
        self._container.seek(pts, stream=self._stream, backward=True, any_frame=False)
        self._frames = self._container.decode(self._stream)
        self._last_pts = None

    def _frame(self, index: int) -> av.VideoFrame:
        if not 0 <= index < len(self._pts):
            raise IndexError(f"{self.path}: frame {index} out of range (video has {len(self._pts)} frames)")
        target = int(self._pts[index])
        key = int(self._key_pts[index])
        if self._last_pts is None or not (key <= self._last_pts < target):
            self._seek(key)
        for frame in self._frames:
            self._last_pts = frame.pts
            if frame.pts == target:
                return frame
            if frame.pts is not None and frame.pts > target:
                break
        # the decoder skipped past the target (or ran out): restart from the keyframe once more
        self._seek(key)
        for frame in self._frames:
            self._last_pts = frame.pts
            if frame.pts == target:
                return frame
        raise ValueError(f"{self.path}: frame {index} (pts {target}) could not be decoded")

    def get(self, index: int, size: ImageSize | None = None) -> np.ndarray:
        """Frame ``index`` as uint8 HxWx3 RGB, or uint16 HxW for grey-16 (depth) videos.

        ``size`` (ImageSize or (height, width)) resizes while converting (bilinear for RGB, nearest for depth).
        """
        return frame_array(self._frame(index), size)

    def get_many(self, indices: list[int], size: ImageSize | None = None) -> list[np.ndarray]:
        """Several frames, decoded in ascending order (each GOP decoded once), returned in request order."""
        out: dict[int, np.ndarray] = {}
        for i in sorted(set(indices)):
            out[i] = self.get(i, size)
        return [out[i] for i in indices]

    def close(self) -> None:
        self._frames = None  # the decode generator holds the codec context
        if self._container is not None:
            self._container.close()
            self._container = None


class DecoderCache:
    """Open decoders kept across samples, least recently used closed first; safe across fork.

    Each process gets its own decoders: after a fork the child drops the ones it inherited (their file
    offsets are shared with the parent) and opens its own on first use. Pickling drops them too, so a
    reader can be sent to DataLoader workers. Frame tables outlive their decoders (many more are kept,
    keyed by file size and mtime), so reopening an evicted video does not demux it again.
    """

    def __init__(self, max_open: int = 64, max_tables: int = 16384):
        self.max_open = max_open
        self.max_tables = max_tables
        self._init()

    def _init(self) -> None:
        self._pid = os.getpid()
        self._decoders: OrderedDict[str, VideoDecoder] = OrderedDict()
        self._locks: dict[str, threading.Lock] = {}
        self._tables: OrderedDict[str, tuple[tuple[int, int], FrameTable]] = OrderedDict()
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        return {"max_open": self.max_open, "max_tables": self.max_tables}

    def __setstate__(self, state: dict) -> None:
        self.max_open, self.max_tables = state["max_open"], state["max_tables"]
        self._init()

    def _check_pid(self) -> None:
        if self._pid != os.getpid():
            self._init()  # inherited through fork: never touch the parent's open files

    def _open(self, path: str) -> VideoDecoder:
        st = os.stat(path)
        stamp = (st.st_size, st.st_mtime_ns)
        with self._lock:
            cached = self._tables.get(path)
        table = cached[1] if cached is not None and cached[0] == stamp else None
        dec = VideoDecoder(Path(path), table)
        if table is None:
            with self._lock:
                self._tables[path] = (stamp, dec.table)
                while len(self._tables) > self.max_tables:
                    self._tables.popitem(last=False)
        return dec

    def _get(self, path: str) -> tuple[VideoDecoder, threading.Lock]:
        self._check_pid()
        with self._lock:
            dec = self._decoders.get(path)
            if dec is not None:
                self._decoders.move_to_end(path)
                return dec, self._locks[path]
        dec = self._open(path)
        with self._lock:
            if path in self._decoders:  # another thread opened it meanwhile
                dec.close()
                return self._decoders[path], self._locks[path]
            self._decoders[path] = dec
            self._locks[path] = threading.Lock()
            while len(self._decoders) > self.max_open:
                old_path, old = self._decoders.popitem(last=False)
                with self._locks.pop(old_path):
                    old.close()
            return dec, self._locks[path]

    def frames(self, path: Path, indices: list[int], size: ImageSize | None = None) -> list[np.ndarray]:
        while True:
            dec, lock = self._get(str(path))
            with lock:
                if dec.closed:  # evicted by another thread between lookup and lock: open it again
                    continue
                return dec.get_many(indices, size)

    def close(self) -> None:
        """Close every decoder (each under its lock, so no thread is cut off mid-decode)."""
        self._check_pid()
        with self._lock:
            items = list(self._decoders.items())
            self._decoders.clear()
            locks = dict(self._locks)
            self._locks.clear()
        for path, dec in items:
            with locks[path]:
                dec.close()


def probe(path: Path) -> dict:
    """Frame count, size, codec and pixel format of a video file (raises on unreadable files)."""
    dec = VideoDecoder(path)
    try:
        return {"frames": len(dec), "width": dec.width, "height": dec.height, "codec": dec.codec,
                "pix_fmt": dec.pix_fmt}
    finally:
        dec.close()
