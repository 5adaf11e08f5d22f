"""DeviceCameras (dostwins/sim/device_cameras.py): every world's policy cameras ray traced on the mjwarp device (Warp's
CPU here) against MuJoCo's OpenGL render of the same world (the host renderer a TwinBatch observes with), after a
reset and after expert steps; each world shows its own layout; cameras the device does not render are refused."""

from __future__ import annotations

import numpy as np
import pytest

from dostwins.replay.metrics import psnr as _psnr
from dostwins.sim import TwinBatch
from dostwins.sim.device_cameras import DeviceCameras
from dostwins.tasks.batched_expert import ExpertBatch

pytestmark = pytest.mark.xdist_group("mjwarp")  # one worker compiles and caches the kernels


def test_device_cameras_render_each_world_as_the_host_does():
    batch = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", controller="joint")
    try:
        obs = batch.reset({0: 1, 1: 2})
        cams = DeviceCameras(batch.physics)
        assert set(cams.views) == set(obs[0]["images"])
        ex = ExpertBatch(batch.worlds)
        for w in (0, 1):
            ex.begin(w)
        for step in range(3):
            got = {v: a for v, a in cams.render().items()}
            for v, img in got.items():
                img = img.numpy()
                assert img.dtype == np.uint8 and img.shape[1:] == obs[0]["images"][v].shape
                for w in (0, 1):  # measured 43.7 dB (front) and 35.7 dB (wrist) at the reset
                    assert _psnr(img[w], obs[w]["images"][v]) > 30, (v, w, step)
                # each world its own episode: the other world's host image is further off
                assert _psnr(img[0], obs[1]["images"][v]) < _psnr(img[0], obs[0]["images"][v]) - 3, (v, step)
            actions, _ = ex.act([0, 1])
            out = batch.step(actions)
            obs = {w: out[w][0] for w in (0, 1)}
    finally:
        batch.close()


def test_device_cameras_refuse_what_the_host_composes():
    batch = TwinBatch("pick_cube", 1, backend="mjwarp", device="cpu", render=False, controller="joint")
    with pytest.raises(ValueError, match=r"no view 'top' in these worlds \(views: "):
        DeviceCameras(batch.physics, views=("top",))
    front = next(c for c in batch.worlds[0].scene.spec.cameras if c.name == "front")
    front.background = "cell_front.png"
    with pytest.raises(ValueError, match="camera 'front' has a background photo"):
        DeviceCameras(batch.physics, views=("front",))
    front.background = None
    assert DeviceCameras(batch.physics, views=("front",)).views == ("front",)


def test_device_step_renders_its_worlds_after_every_step():
    """DeviceStep with cameras: after the reset and every step its images show the state the host twin stepped
    by the same actions shows (TwinBatch.step's observations, rendered by MuJoCo's OpenGL)."""
    from dostwins.sim.device_step import DeviceStep

    ref = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", controller="joint")
    dev = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", render=False, controller="joint")
    try:
        obs = ref.reset({0: 3, 1: 4})
        ex = ExpertBatch(ref.worlds)
        for w in (0, 1):
            ex.begin(w)
        ds = DeviceStep(dev.physics, cameras=DeviceCameras(dev.physics))
        r = ds.reset({0: 3, 1: 4})
        for step in range(4):
            for v, img in r.images.items():
                for w in (0, 1):
                    assert _psnr(img.numpy()[w], obs[w]["images"][v]) > 30, (v, w, step)
            actions, _ = ex.act([0, 1])
            out = ref.step(actions)
            obs = {w: out[w][0] for w in (0, 1)}
            r = ds.step(np.stack([actions[0], actions[1]]))
        with pytest.raises(ValueError, match="the cameras render another physics' worlds"):
            DeviceStep(dev.physics, cameras=DeviceCameras(ref.physics))
    finally:
        ref.close()
        dev.close()


def test_a_batch_observes_with_its_cameras_on_the_device():
    """TwinBatch(cameras_on_device=True): the observations' images come from one device render of every world
    (copied to the host), as the host renderer's of the same worlds; refused off mjwarp and for depth."""
    ref = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", controller="joint")
    dev = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", controller="joint", cameras_on_device=True)
    try:
        assert dev.viewer is None and dev.cameras is not None
        want, got = ref.reset({0: 5, 1: 6}), dev.reset({0: 5, 1: 6})
        ex = ExpertBatch(ref.worlds)
        for w in (0, 1):
            ex.begin(w)
        for _ in range(3):
            for w in (0, 1):
                np.testing.assert_array_equal(got[w]["state"], want[w]["state"])
                assert set(got[w]["images"]) == set(want[w]["images"])
                for v, img in got[w]["images"].items():
                    assert img.dtype == np.uint8 and _psnr(img, want[w]["images"][v]) > 30, (w, v)
            actions, _ = ex.act([0, 1])
            kept = {v: (img, img.copy()) for v, img in got[0]["images"].items()}
            want = {w: o[0] for w, o in ref.step(actions).items()}
            got = {w: o[0] for w, o in dev.step(actions).items()}
            for v, (img, snap) in kept.items():  # an observation's pixels are its own: the next render leaves them
                np.testing.assert_array_equal(img, snap)
    finally:
        ref.close()
        dev.close()
    with pytest.raises(ValueError, match="cameras_on_device renders the mjwarp backend's worlds' images"):
        TwinBatch("pick_cube", 2, backend="mujoco", cameras_on_device=True)
    with pytest.raises(ValueError, match="depth True"):
        TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", cameras_on_device=True, depth=True)
    with pytest.raises(ValueError, match="TwinBatch.device_images leaves the images of cameras_on_device on the "
                                         "device: set cameras_on_device=True"):
        TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", device_images=True)
