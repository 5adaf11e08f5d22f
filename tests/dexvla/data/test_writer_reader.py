"""Writer -> reader round trips, atomic episodes, appending, and the writer's refusals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from dexvla.data.errors import DexdataError
from dexvla.data.meta import CameraSpec, DatasetMeta, VideoSettings
from dexvla.data.reader import DexdataReader
from dexvla.data.validate import validate
from dexvla.data.writer import DexdataWriter


def meta(depth: bool = False, **kw) -> DatasetMeta:
    return DatasetMeta(fps=10, cameras=[CameraSpec("top", 32, 48, depth=depth), CameraSpec("wrist", 24, 24)],
                       state_names=[f"s{i}" for i in range(5)], non_delta_dims=[4], **kw)


def smooth(h, w, t, c=0):
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    img = np.stack([np.sin(5 * xx + 0.2 * t + c), np.cos(4 * yy - 0.1 * t), np.sin(3 * (xx + yy) + c)], -1)
    return (img * 90 + 128).astype(np.uint8)


def write_episode(w, n, rng, with_action=False, depth=False, **kw):
    frames = []
    with w.episode(**kw) as ep:
        for t in range(n):
            f = {"images": {"top": smooth(32, 48, t), "wrist": smooth(24, 24, t, 1)},
                 "state": rng.normal(size=5).astype(np.float32),
                 "action": rng.normal(size=5).astype(np.float32) if with_action else None,
                 "depths": {"top": rng.uniform(0.2, 2.0, (32, 48))} if depth else None}
            ep.add_frame(images=f["images"], state=f["state"], action=f["action"], depths=f["depths"],
                         prompt=f"step {t}", note={"t": t, "tag": "x"})
            frames.append(f)
    return frames


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    with DexdataWriter(tmp_path / "ds", meta(depth=True)) as w:
        eps = [write_episode(w, 12, rng, depth=True, meta={"seed": 1}),
               write_episode(w, 7, rng, with_action=True, depth=True)]
    r = DexdataReader(tmp_path / "ds")
    assert (r.num_episodes, len(r)) == (2, 19)
    assert [e.name for e in r.episodes] == ["ep_000001", "ep_000002"]
    assert r.meta.episodes["ep_000001"] == {"seed": 1, "action_source": "next_state"}
    assert r.meta.episodes["ep_000002"]["action_source"] == "stored"
    for e, frames in enumerate(eps):
        table = r.table(e)
        np.testing.assert_array_equal(table.state, np.stack([f["state"] for f in frames]))  # bit-exact
        for t, f in enumerate(frames):
            imgs = r.images(e, t)
            # 4:2:0 chroma subsampling costs a few levels on tiny, colourful images
            assert np.abs(imgs["images_1"].astype(int) - f["images"]["top"]).mean() < 6
            assert np.abs(imgs["images_2"].astype(int) - f["images"]["wrist"]).mean() < 6
            d = r.depths(e, t)["depths_1"]
            assert np.abs(d - f["depths"]["top"]).max() <= 0.0005 + 1e-6  # 1 mm steps
            assert table.prompts[t] == f"step {t}"
            assert table.line(t)["note"] == {"t": t, "tag": "x"}
    np.testing.assert_array_equal(r.table(1).action, np.stack([f["action"] for f in eps[1]]))


def test_lossless_video_round_trip_is_bit_identical(tmp_path):
    rng = np.random.default_rng(1)
    with DexdataWriter(tmp_path / "ds", meta(video=VideoSettings(codec="h264-lossless"))) as w:
        frames = write_episode(w, 6, rng)
    r = DexdataReader(tmp_path / "ds")
    for t in (5, 0, 3):
        assert np.array_equal(r.images(0, t)["images_1"], frames[t]["images"]["top"])


def test_sample_has_future_actions_and_resized_images(tmp_path):
    rng = np.random.default_rng(2)
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        frames = write_episode(w, 10, rng)
    r = DexdataReader(tmp_path / "ds")
    s = r.sample(0, 7, horizon=5, image_size=(16, 16))
    states = np.stack([f["state"] for f in frames])
    np.testing.assert_array_equal(s["actions"], np.concatenate([states[8:], states[9:]]))  # next states, then hold
    assert s["images"]["images_1"].shape == (16, 16, 3) and s["prompt"] == "step 7"
    assert r.locate(3) == (0, 3)
    with pytest.raises(IndexError):
        r.locate(10)


def test_append_and_names(tmp_path):
    rng = np.random.default_rng(3)
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        write_episode(w, 3, rng)
        write_episode(w, 3, rng, name="custom-name")
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        write_episode(w, 4, rng)
        with pytest.raises(DexdataError, match="episode exists"):
            w.episode(name="custom-name")
        with pytest.raises(DexdataError, match="episode names use"):
            w.episode(name="../x")
    r = DexdataReader(tmp_path / "ds")
    assert [e.name for e in r.episodes] == ["custom-name", "ep_000001", "ep_000002"]
    assert len(r) == 10


def test_incompatible_append_and_second_writer_are_refused(tmp_path):
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        with pytest.raises(DexdataError, match="another writer"):
            DexdataWriter(tmp_path / "ds", meta())
        write_episode(w, 2, np.random.default_rng(0))
    other = DatasetMeta(fps=30, cameras=[CameraSpec("top", 32, 48), CameraSpec("wrist", 24, 24)], state_dim=5)
    with pytest.raises(DexdataError, match="fps is 10"):
        DexdataWriter(tmp_path / "ds", other)


@pytest.mark.parametrize("bad, match", [
    (dict(images={"top": smooth(32, 48, 0)}), "images for"),
    (dict(images={"top": smooth(32, 40, 0), "wrist": smooth(24, 24, 0)}), r"image of top is uint8\[32, 40, 3\]"),
    (dict(state=[np.nan] * 5), "state holds NaN"),
    (dict(state=[1e39] + [0.0] * 4), "state holds NaN, inf or values beyond float32"),
    (dict(state=[1.0] * 4), "state has 4 values"),
    (dict(action=[np.inf] * 5), "action holds NaN, inf or values beyond float32"),
    (dict(prompt=None), "no prompt"),
    (dict(state=None), "robot frames need a state"),
    (dict(action=[0.0] * 5), "every frame of an episode has an action or none"),
    (dict(extra={"images_9": 1}), "reserved"),
])
def test_bad_frames_leave_no_trace(tmp_path, bad, match):
    good = dict(images={"top": smooth(32, 48, 0), "wrist": smooth(24, 24, 0)}, state=[0.0] * 5, prompt="p")
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        with w.episode() as ep:
            ep.add_frame(**good)
            extra = bad.pop("extra", {})
            with pytest.raises(DexdataError, match=match) as info:
                ep.add_frame(**{**good, **bad}, **extra)
            assert str(info.value).startswith("episode ep_000001, frame 1: ")
            ep.add_frame(**good)  # the refused frame left the episode usable
    r = DexdataReader(tmp_path / "ds")
    assert len(r) == 2
    assert validate(tmp_path / "ds", progress=False).ok


def test_exception_inside_episode_discards_it(tmp_path):
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        write_episode(w, 3, np.random.default_rng(0))
        with pytest.raises(RuntimeError):
            with w.episode() as ep:
                ep.add_frame(images={"top": smooth(32, 48, 0), "wrist": smooth(24, 24, 0)}, state=[0] * 5, prompt="p")
                raise RuntimeError("robot fell over")
    files = sorted(p.name for p in (tmp_path / "ds").rglob("*") if p.is_file())
    assert not [f for f in files if ".tmp-" in f]
    assert DexdataReader(tmp_path / "ds").num_episodes == 1
    records = [json.loads(line)["episode"] for line in (tmp_path / "ds" / "episodes.jsonl").read_text().splitlines()]
    assert records == ["ep_000001"]


def test_killed_writer_leaves_no_half_episode(tmp_path):
    """SIGKILL in the middle of an episode: readers see only the complete ones; the next writer cleans up."""
    root = tmp_path / "ds"
    code = textwrap.dedent(f"""
        import sys, numpy as np
        from dexvla.data.synthetic import synthetic_meta, synthetic_episode
        from dexvla.data.writer import DexdataWriter
        rng = np.random.default_rng(0)
        with DexdataWriter({str(root)!r}, synthetic_meta((32, 32))) as w:
            for e in range(2):
                with w.episode() as ep:
                    for f in synthetic_episode(rng, 8, (32, 32)):
                        ep.add_frame(images=f["images"], state=f["state"], prompt=f["prompt"])
            with w.episode() as ep:
                for i, f in enumerate(synthetic_episode(rng, 1000, (32, 32))):
                    ep.add_frame(images=f["images"], state=f["state"], prompt=f["prompt"])
                    if i == 20:
                        print("MID", flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "MID"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    leftovers = [p for p in root.rglob("*") if ".tmp-" in p.name]
    assert leftovers, "the killed writer should have left temporary files behind"
    r = DexdataReader(root, write_cache=False)
    assert (r.num_episodes, len(r)) == (2, 16)
    rep = validate(root, progress=False)
    assert rep.ok and any("interrupted write" in w.message for w in rep.warnings)
    from dexvla.data.synthetic import synthetic_meta

    with DexdataWriter(root, synthetic_meta((32, 32))):
        pass
    assert not [p for p in root.rglob("*") if ".tmp-" in p.name]
    assert DexdataReader(root).num_episodes == 2


def test_commit_redone_after_a_kill_at_its_rename_keeps_one_record(tmp_path):
    """SIGKILL right before an episode's jsonl is renamed into place, after its record went to episodes.jsonl:
    the episode is not visible; committing it again (what a resumed collection does) leaves one record."""
    root = tmp_path / "ds"
    code = textwrap.dedent(f"""
        import os, signal, sys
        import numpy as np
        from dexvla.data.synthetic import synthetic_meta, synthetic_episode
        from dexvla.data.writer import DexdataWriter

        def kill_at_commit_point(event, args):  # os.replace raises the os.rename audit event
            if event == "os.rename" and str(args[1]).endswith("jsonl/ep_000002.jsonl"):
                os.kill(os.getpid(), signal.SIGKILL)

        sys.addaudithook(kill_at_commit_point)
        rng = np.random.default_rng(0)
        with DexdataWriter({str(root)!r}, synthetic_meta((32, 32))) as w:
            for e in range(2):
                with w.episode(meta={{"seed": e}}) as ep:
                    for f in synthetic_episode(rng, 4, (32, 32)):
                        ep.add_frame(images=f["images"], state=f["state"], prompt=f["prompt"])
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    records = root / "episodes.jsonl"
    assert [json.loads(x)["episode"] for x in records.read_text().splitlines()] == ["ep_000001", "ep_000002"]
    assert [e.name for e in DexdataReader(root, write_cache=False).episodes] == ["ep_000001"]

    from dexvla.data.synthetic import synthetic_episode, synthetic_meta

    rng = np.random.default_rng(1)
    for _ in range(2):  # the recovery, and a second commit of the same episode as it is
        with DexdataWriter(root, synthetic_meta((32, 32)), overwrite_episodes=True) as w:
            with w.episode(name="ep_000002", meta={"seed": 1}) as ep:
                for f in synthetic_episode(rng, 4, (32, 32)):
                    ep.add_frame(images=f["images"], state=f["state"], prompt=f["prompt"])
        lines = [json.loads(x) for x in records.read_text().splitlines()]
        assert [(x["episode"], x["seed"]) for x in lines] == [("ep_000001", 0), ("ep_000002", 1)]
    r = DexdataReader(root)
    assert [e.name for e in r.episodes] == ["ep_000001", "ep_000002"] and r.meta.episodes["ep_000002"]["seed"] == 1
    rep = validate(root, progress=False)
    assert rep.ok and not rep.warnings, [str(p) for p in rep.problems + rep.warnings]


def test_attach_video_checks_frame_count(tmp_path):
    from dexvla.data.video import VideoEncoder

    src = tmp_path / "ready.mp4"
    with VideoEncoder(src, 48, 32, 10) as enc:
        for t in range(3):
            enc.write(smooth(32, 48, t))
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        with pytest.raises(DexdataError, match="attached video of top has 3 frames, the episode 2"):
            with w.episode() as ep:
                ep.attach_video("top", src)
                for t in range(2):
                    ep.add_frame(images={"wrist": smooth(24, 24, t)}, state=[0] * 5, prompt="p")
    assert not list((tmp_path / "ds" / "jsonl").glob("*.jsonl"))
    assert not [p for p in (tmp_path / "ds").rglob("*") if ".tmp-" in p.name]


def test_reader_errors_name_the_file(tmp_path):
    with pytest.raises(DexdataError, match="no such dataset folder"):
        DexdataReader(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DexdataError, match="no jsonl/ folder"):
        DexdataReader(tmp_path / "empty")
    rng = np.random.default_rng(0)
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        write_episode(w, 3, rng)
    (tmp_path / "ds" / "video" / "top" / "ep_000001.mp4").unlink()
    r = DexdataReader(tmp_path / "ds")
    with pytest.raises(DexdataError, match=r"top/ep_000001\.mp4: missing \(referenced by ep_000001\.jsonl as "
                                           r"images_1\)"):
        r.images(0, 1)
    jl = tmp_path / "ds" / "jsonl" / "ep_000001.jsonl"
    jl.write_text(jl.read_text().replace('"state":[', '"state":["x",', 1))
    r = DexdataReader(tmp_path / "ds")
    with pytest.raises(DexdataError, match=r"ep_000001\.jsonl:1: state must be a list of numbers"):
        r.table(0)


def test_dataset_without_meta_json_is_inferred(tmp_path, caplog):
    rng = np.random.default_rng(0)
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        write_episode(w, 4, rng)
    (tmp_path / "ds" / "meta.json").unlink()
    with caplog.at_level("WARNING", logger="dexvla.data"):
        r = DexdataReader(tmp_path / "ds")
    assert "no meta.json" in caplog.text and "fps 30 assumed" in caplog.text
    assert r.meta.inferred and [(c.key, c.height, c.width) for c in r.meta.cameras] == [
        ("images_1", 32, 48), ("images_2", 24, 24)]
    assert r.meta.state_dim == 5 and r.images(0, 2)["images_2"].shape == (24, 24, 3)


def test_threads_share_one_reader(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(0)
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        for _ in range(3):
            write_episode(w, 8, rng)
    r = DexdataReader(tmp_path / "ds")
    ref = {i: r.images(*r.locate(i))["images_1"] for i in range(len(r))}
    r2 = DexdataReader(tmp_path / "ds", max_open_videos=2)
    order = list(np.random.default_rng(1).integers(0, len(r), 200))
    t0 = time.time()
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda i: (i, r2.images(*r2.locate(int(i)))["images_1"]), order))
    assert time.time() - t0 < 60
    assert all(np.array_equal(img, ref[int(i)]) for i, img in got)


def test_overwrite_hides_the_old_episode_before_replacing_its_videos(tmp_path, monkeypatch):
    """A crash between replacing videos and renaming the new jsonl must not pair old lines with new videos."""
    rng = np.random.default_rng(0)
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        write_episode(w, 10, rng)
        write_episode(w, 6, rng)
    real_replace = os.replace
    calls = []

    def crash_after_first_video(src, dst):
        real_replace(src, dst)
        calls.append(dst)
        if str(dst).endswith(".mp4"):
            raise OSError("power cut")

    with DexdataWriter(tmp_path / "ds", meta(), overwrite_episodes=True) as w:
        monkeypatch.setattr(os, "replace", crash_after_first_video)
        with pytest.raises(OSError, match="power cut"):
            write_episode(w, 3, rng, name="ep_000001")
        monkeypatch.setattr(os, "replace", real_replace)
    r = DexdataReader(tmp_path / "ds")
    assert [e.name for e in r.episodes] == ["ep_000002"]  # the overwritten one is hidden, not mixed
    assert validate(tmp_path / "ds", progress=False).ok
    with DexdataWriter(tmp_path / "ds", meta(), overwrite_episodes=True) as w:
        write_episode(w, 3, rng, name="ep_000001")
    r = DexdataReader(tmp_path / "ds")
    assert len(r) == 9 and r.images(0, 2)["images_1"].shape == (32, 48, 3)
    assert validate(tmp_path / "ds", progress=False).ok
    assert not [p for p in (tmp_path / "ds").rglob("*") if ".tmp-" in p.name]


def test_overwrite_replaces_an_episode(tmp_path):
    rng = np.random.default_rng(0)
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        write_episode(w, 10, rng)
    with DexdataWriter(tmp_path / "ds", meta(), overwrite_episodes=True) as w:
        frames = write_episode(w, 4, rng, name="ep_000001", meta={"take": 2})
    r = DexdataReader(tmp_path / "ds")
    assert len(r) == 4 and r.meta.episodes["ep_000001"]["take"] == 2
    records = [json.loads(x) for x in (tmp_path / "ds" / "episodes.jsonl").read_text().splitlines()]
    assert [(x["episode"], x.get("take")) for x in records] == [("ep_000001", 2)]  # replaced, not repeated
    np.testing.assert_array_equal(r.table(0).state, np.stack([f["state"] for f in frames]))
    assert validate(tmp_path / "ds", progress=False).ok


def test_episodes_open_at_once_get_their_own_names(tmp_path):
    rng = np.random.default_rng(0)
    small = {"top": smooth(32, 48, 0), "wrist": smooth(24, 24, 0)}
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        a, b = w.episode(prompt="a"), w.episode(prompt="b")
        assert (a.name, b.name) == ("ep_000001", "ep_000002")
        with pytest.raises(DexdataError, match="already open"):
            w.episode(name="ep_000001")
        for ep, n in ((a, 3), (b, 5)):
            for _ in range(n):
                ep.add_frame(images=small, state=rng.normal(size=5))
        b.commit()
        a.commit()
    r = DexdataReader(tmp_path / "ds")
    assert [(e.name, e.frames) for e in r.episodes] == [("ep_000001", 3), ("ep_000002", 5)]
    assert r.table(1).prompts[0] == "b" and validate(tmp_path / "ds", progress=False).ok


def test_appending_keeps_the_dataset_metadata(tmp_path):
    rng = np.random.default_rng(0)
    full = meta(robot="panda", extra={"calib": {"cam": 1}})
    with DexdataWriter(tmp_path / "ds", full) as w:
        write_episode(w, 2, rng)
    bare = DatasetMeta(fps=10, cameras=[CameraSpec("top", 32, 48), CameraSpec("wrist", 24, 24)],
                       non_delta_dims=[4], extra={"operator": "kim"})
    with DexdataWriter(tmp_path / "ds", bare) as w:
        write_episode(w, 2, rng)
    m = DexdataReader(tmp_path / "ds").meta
    assert (m.robot, m.state_names, m.extra) == ("panda", [f"s{i}" for i in range(5)],
                                                  {"calib": {"cam": 1}, "operator": "kim"})
    with pytest.raises(DexdataError, match="periodic_range"):
        DexdataWriter(tmp_path / "ds", meta(periodic_range=1.0))
    with pytest.raises(DexdataError, match="robot is 'panda'"):
        DexdataWriter(tmp_path / "ds", meta(robot="ur5e"))


def test_append_with_other_video_settings_records_them_per_episode(tmp_path):
    rng = np.random.default_rng(0)
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        write_episode(w, 2, rng)
    with DexdataWriter(tmp_path / "ds", meta(video=VideoSettings(gop=2, crf=30))) as w:
        write_episode(w, 2, rng)
    m = DexdataReader(tmp_path / "ds").meta
    assert m.video == VideoSettings() and "video" not in m.episodes["ep_000001"]
    assert m.episodes["ep_000002"]["video"]["gop"] == 2


def test_attach_video_leaves_the_source_on_abort(tmp_path):
    from dexvla.data.video import VideoEncoder

    src = tmp_path / "ready.mp4"
    with VideoEncoder(src, 48, 32, 10) as enc:
        enc.write(smooth(32, 48, 0))
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        with pytest.raises(RuntimeError):
            with w.episode() as ep:
                ep.attach_video("top", src)
                ep.add_frame(images={"wrist": smooth(24, 24, 0)}, state=[0] * 5, prompt="p")
                raise RuntimeError("stop")
        assert src.exists()
        with w.episode() as ep:
            ep.attach_video("top", src)
            ep.add_frame(images={"wrist": smooth(24, 24, 0)}, state=[0] * 5, prompt="p")
    assert not src.exists()  # moved in at commit
    assert validate(tmp_path / "ds", progress=False).ok


def test_camera_names_cannot_collide_with_depth_folders():
    with pytest.raises(DexdataError, match="may not end in '_depth'"):
        DatasetMeta(fps=10, cameras=[CameraSpec("a", 8, 8, depth=True), CameraSpec("a_depth", 8, 8)])


def test_state_dims_stay_fixed_within_an_episode(tmp_path):
    with DexdataWriter(tmp_path / "ds", DatasetMeta(fps=10, cameras=[CameraSpec("top", 32, 48)])) as w:
        with w.episode(prompt="p") as ep:
            ep.add_frame(images={"top": smooth(32, 48, 0)}, state=[1.0, 2.0])
            with pytest.raises(DexdataError, match="state has 0 values, earlier frames of the episode have 2"):
                ep.add_frame(images={"top": smooth(32, 48, 1)}, is_robot=False)
            ep.add_frame(images={"top": smooth(32, 48, 1)}, state=[1.0, 2.0], is_robot=False)
    assert validate(tmp_path / "ds", progress=False).ok


def test_episode_records_survive_a_torn_append_but_not_garbage(tmp_path):
    rng = np.random.default_rng(0)
    with DexdataWriter(tmp_path / "ds", meta()) as w:
        write_episode(w, 2, rng, meta={"seed": 4})
    log = tmp_path / "ds" / "episodes.jsonl"
    with open(log, "a") as f:
        f.write('{"episode": "ep_000009", "se')  # a crash while appending
    assert DexdataReader(tmp_path / "ds").meta.episodes["ep_000001"]["seed"] == 4
    with DexdataWriter(tmp_path / "ds", meta()) as w:  # the next append cuts the torn tail off first
        write_episode(w, 2, rng, meta={"seed": 5})
    assert [json.loads(x)["episode"] for x in log.read_text().splitlines()] == ["ep_000001", "ep_000002"]
    assert DexdataReader(tmp_path / "ds").meta.episodes["ep_000002"]["seed"] == 5
    log.write_text('{"episode": "ep_000001"}\nnot json\n{"episode": "ep_000002"}\n')
    with pytest.raises(DexdataError, match=r"episodes\.jsonl:2: episode record is not valid JSON"):
        DexdataReader(tmp_path / "ds")
    rep = validate(tmp_path / "ds", progress=False)
    assert [(p.path.endswith("episodes.jsonl"), p.line) for p in rep.problems] == [(True, 2)]
