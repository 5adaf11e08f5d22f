"""Video encode/decode: round trips, random access against a sequential decode, fork safety."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap

import av
import numpy as np
import pytest

from dexvla.data.meta import VideoSettings
from dexvla.data.video import DecoderCache, VideoDecoder, VideoEncoder, probe


def scene(n: int, h: int = 48, w: int = 64) -> list[np.ndarray]:
    """Smooth moving gradients: compressible like camera footage."""
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    frames = []
    for i in range(n):
        img = np.empty((h, w, 3))
        img[..., 0] = np.sin(6 * xx + 0.3 * i)
        img[..., 1] = np.cos(5 * yy - 0.2 * i)
        img[..., 2] = np.sin(4 * (xx + yy) + 0.5 * i)
        frames.append(((img + 1) * 127.5).astype(np.uint8))
    return frames


def encode(path, frames, settings=VideoSettings(), fps=10.0):
    h, w = frames[0].shape[:2]
    with VideoEncoder(path, w, h, fps, settings) as enc:
        for f in frames:
            enc.write(f)
    return path


def sequential(path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


@pytest.mark.parametrize("codec", ["h264", "hevc", "av1"])
def test_lossy_round_trip_within_codec_tolerance(tmp_path, codec):
    frames = scene(30)
    path = encode(tmp_path / "v.mp4", frames, VideoSettings(codec=codec, crf=18, gop=5))
    dec = VideoDecoder(path)
    assert len(dec) == 30
    for i in (0, 7, 29, 3):
        err = np.abs(dec.get(i).astype(int) - frames[i]).mean()
        assert err < 4.0, (codec, i, err)


def test_lossless_is_bit_identical(tmp_path):
    frames = [np.random.default_rng(i).integers(0, 256, (32, 48, 3), dtype=np.uint8) for i in range(12)]
    dec = VideoDecoder(encode(tmp_path / "v.mp4", frames, VideoSettings(codec="h264-lossless", gop=4)))
    for i in (11, 0, 5, 6):
        assert np.array_equal(dec.get(i), frames[i])


def test_depth_is_exact_uint16(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 65536, (24, 40), dtype=np.uint16) for _ in range(8)]
    with VideoEncoder(tmp_path / "d.mp4", 40, 24, 10, depth=True) as enc:
        for f in frames:
            enc.write(f)
    dec = VideoDecoder(tmp_path / "d.mp4")
    assert dec.pix_fmt == "gray16le"
    for i in (7, 0, 3):
        assert np.array_equal(dec.get(i), frames[i])


@pytest.mark.parametrize("gop", [1, 4, 12])
def test_random_access_equals_sequential_decode(tmp_path, gop):
    path = encode(tmp_path / "v.mp4", scene(40), VideoSettings(gop=gop))
    ref = sequential(path)
    dec = VideoDecoder(path)
    order = np.random.default_rng(gop).permutation(40).tolist() + [5, 6, 7, 39, 0, 0]
    for i in order:
        assert np.array_equal(dec.get(i), ref[i]), i
    assert [np.array_equal(a, ref[i]) for a, i in zip(dec.get_many([9, 2, 9, 30]), [9, 2, 9, 30])] == [True] * 4


def test_keyframe_interval_is_respected(tmp_path):
    path = encode(tmp_path / "v.mp4", scene(30), VideoSettings(gop=5))
    with av.open(str(path)) as c:
        keys = [p.is_keyframe for p in c.demux(video=0) if p.size]
    assert sum(keys) >= 6 and keys[0]
    assert max(np.diff(np.flatnonzero(keys))) <= 5


def test_odd_sizes_and_resize(tmp_path):
    frames = scene(6, h=31, w=45)
    dec = VideoDecoder(encode(tmp_path / "v.mp4", frames))
    assert (dec.height, dec.width) == (31, 45)
    assert np.abs(dec.get(2).astype(int) - frames[2]).mean() < 6
    assert dec.get(2, size=(16, 20)).shape == (16, 20, 3)


def test_bad_frames_are_refused(tmp_path):
    with VideoEncoder(tmp_path / "v.mp4", 32, 24, 10) as enc:
        with pytest.raises(ValueError, match=r"frame 0 is uint8\[24, 30, 3\], expected uint8\[24, 32, 3\]"):
            enc.write(np.zeros((24, 30, 3), np.uint8))
        with pytest.raises(ValueError, match="float32"):
            enc.write(np.zeros((24, 32, 3), np.float32))
        enc.write(np.zeros((24, 32, 3), np.uint8))
    assert probe(tmp_path / "v.mp4")["frames"] == 1


def test_out_of_range_and_unreadable(tmp_path):
    dec = VideoDecoder(encode(tmp_path / "v.mp4", scene(5)))
    with pytest.raises(IndexError, match="frame 5 out of range"):
        dec.get(5)
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video at all" * 100)
    with pytest.raises(av.error.FFmpegError):
        VideoDecoder(bad)


def test_decoder_cache_bounds_and_pickles(tmp_path):
    paths = [encode(tmp_path / f"v{i}.mp4", scene(4)) for i in range(5)]
    cache = DecoderCache(max_open=2)
    for p in paths:
        cache.frames(p, [1])
    assert len(cache._decoders) == 2
    clone = pickle.loads(pickle.dumps(cache))
    assert clone.max_open == 2 and len(clone._decoders) == 0
    assert np.array_equal(clone.frames(paths[0], [3])[0], cache.frames(paths[0], [3])[0])


def test_decoding_after_fork_does_not_hang(tmp_path):
    """A parent that decoded (decoders open) forks; the child decodes the same and other files.

    FFmpeg's thread pools do not survive fork; the decoders and conversions must not use them."""
    encode(tmp_path / "a.mp4", scene(20))
    encode(tmp_path / "b.mp4", scene(20))
    code = textwrap.dedent(f"""
        import os, sys
        from dexvla.data.video import DecoderCache
        cache = DecoderCache()
        cache.frames({str(tmp_path / 'a.mp4')!r}, [3, 15], size=(24, 32))
        pid = os.fork()
        if pid == 0:
            cache.frames({str(tmp_path / 'a.mp4')!r}, [7], size=(24, 32))
            cache.frames({str(tmp_path / 'b.mp4')!r}, [2])
            os._exit(0)
        _, status = os.waitpid(pid, 0)
        sys.exit(os.waitstatus_to_exitcode(status))
    """)
    res = subprocess.run([sys.executable, "-c", code], timeout=60, capture_output=True, text=True,
                         env={**os.environ, "PYTHONFAULTHANDLER": "1"})
    assert res.returncode == 0, res.stderr


def test_frame_tables_outlive_evicted_decoders(tmp_path):
    a, b = encode(tmp_path / "a.mp4", scene(6)), encode(tmp_path / "b.mp4", scene(6))
    cache = DecoderCache(max_open=1)
    cache.frames(a, [1])
    first = cache._decoders[str(a)].table
    cache.frames(b, [1])  # evicts a
    assert str(a) not in cache._decoders
    cache.frames(a, [2])
    assert cache._decoders[str(a)].table[0] is first[0]  # reused, not demuxed again
    encode(a, scene(9))  # rewritten: new size/mtime, new table
    cache.frames(b, [0])
    assert len(cache.frames(a, [8])) == 1 and len(cache._decoders[str(a)].table[0]) == 9
