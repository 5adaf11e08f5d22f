"""DeviceSplats (dostwins/sim/device_splats.py), through DeviceCameras: every world's splat and hybrid cameras drawn on
the mjwarp device (Warp's CPU here) from the device's own state, against the host renderer a TwinBatch observes with
(TwinRenderer, one world at a time): each world's bodies, colours and lights, the floor behind the splats, a scanned
body composited by depth with the meshes of the rest."""

from __future__ import annotations

import numpy as np
import pytest

from dexvla.data.imagesize import ImageSize
from dostwins.assets import REPO_ASSETS
from dostwins.env import TwinEnv
from dostwins.render.splats import write_ply
from dostwins.render.twin import mesh_splats
from dostwins.replay.metrics import psnr
from dostwins.sim import TwinBatch
from dostwins.sim.device_cameras import DeviceCameras
from dostwins.sim.device_splats import DeviceSplats
from dostwins.tasks.batched_expert import ExpertBatch

pytestmark = pytest.mark.xdist_group("mjwarp")  # one worker compiles and caches the kernels

SIZE = ImageSize(height=64, width=64)


def _compare(cams: DeviceCameras, obs: dict, worlds: list[int], floor: float, where: str) -> None:
    imgs = {v: a.numpy().copy() for v, a in cams.render().items()}
    for v, img in imgs.items():
        assert img.dtype == np.uint8 and img.shape == (len(worlds), SIZE.height, SIZE.width, 3)
        for w in worlds:
            got = psnr(img[w], obs[w]["images"][v])
            assert got > floor, (where, v, w, got)
            other = psnr(img[w], obs[(w + 1) % len(worlds)]["images"][v])
            assert other < got - 10, (where, v, w, got, other)  # its own world, not another's


def test_splat_cameras_on_the_device_are_the_host_renders_of_each_world():
    """Three worlds of pick_cube in splat mode (each its own cube colour and place), after the reset and after
    expert steps: 60-61 dB against the host's splat render of each world when measured (the floor behind the
    splats is ray traced on the device, drawn by OpenGL on the host); 19-24 dB against another world's."""
    batch = TwinBatch("pick_cube", 3, backend="mjwarp", device="cpu", controller="joint", render_mode="splat",
                      image_size=SIZE)
    try:
        obs = batch.reset({0: 1, 1: 2, 2: 0})
        cams = DeviceCameras(batch.physics, render_mode="splat")
        assert cams.meshes == () and set(cams.splats.views) == set(obs[0]["images"])
        rgba = batch.physics.m.geom_rgba.numpy()
        assert rgba.shape[0] == 3 and not np.allclose(rgba[0], rgba[1])  # the worlds' own colours
        _compare(cams, obs, [0, 1, 2], 45, "reset")
        ex = ExpertBatch(batch.worlds)
        for w in range(3):
            ex.begin(w)
        for _ in range(3):
            actions, _ = ex.act([0, 1, 2])
            out = batch.step(actions)
        _compare(cams, {w: out[w][0] for w in range(3)}, [0, 1, 2], 45, "steps")
    finally:
        batch.close()


def test_each_world_has_its_own_lights_and_colours():
    """A world whose lights are dimmed and whose table is recoloured on the host (its layout loaded to the device)
    looks so on the device, and the other worlds do not."""
    batch = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", controller="joint", render_mode="splat",
                      image_size=SIZE)
    try:
        batch.reset({0: 1, 1: 1})
        cams = DeviceCameras(batch.physics, render_mode="splat")
        before = cams.render()["front"].numpy().copy()
        m = batch.worlds[1].model
        m.light_diffuse[:] *= 0.3
        table = m.geom("table").id
        m.geom_rgba[table, :3] = (0.1, 0.6, 0.2)
        batch.physics.load([1])
        after = cams.render()["front"].numpy().copy()
        assert np.array_equal(after[0], before[0])  # world 0 untouched
        host = batch.observation(1)["images"]["front"]
        assert psnr(after[1], host) > 45, psnr(after[1], host)
        assert psnr(after[1], before[1]) < 25
    finally:
        batch.close()


def test_a_hybrid_camera_composites_a_scanned_body_with_the_meshes(tmp_path):
    """A scene whose cube is a scan (splats in its frame): in hybrid mode the device draws the cube's splats over the
    ray-traced meshes of everything else, by depth, as the host composites them with OpenGL."""
    env = TwinEnv("pick_cube", render=False)
    cube = env.model.body("cube").id
    made = mesh_splats(env.scene, [cube], spacing=0.002)
    scan = made.lit(env.scene).subset(np.flatnonzero(made.body == cube))
    write_ply(scan, tmp_path / "cube.ply")
    text = (REPO_ASSETS / "scenes" / "pick_cube.toml").read_text()
    (tmp_path / "scanned.toml").write_text(text + f'\n[[splats]]\npath = "{tmp_path / "cube.ply"}"\nbody = "cube"\n')
    batch = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", controller="joint", render_mode="hybrid",
                      image_size=SIZE, scene=str(tmp_path / "scanned.toml"))
    try:
        obs = batch.reset({0: 1, 1: 2})
        cams = DeviceCameras(batch.physics, render_mode="hybrid")
        assert cams.meshes == () and cams.splats.renderer.splat_count == len(scan)
        _compare(cams, obs, [0, 1], 33, "hybrid")
    finally:
        batch.close()


def test_a_batch_observes_its_splat_cameras_rendered_on_the_device():
    """TwinBatch(cameras_on_device=True) in splat mode: its observations are the device's render of each world, as
    close to a host-rendered batch's as DeviceCameras' own."""
    kw = dict(controller="joint", render_mode="splat", image_size=SIZE)
    dev = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", cameras_on_device=True, **kw)
    host = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", **kw)
    try:
        a, b = dev.reset({0: 4, 1: 5}), host.reset({0: 4, 1: 5})
        for w in (0, 1):
            for v in a[w]["images"]:
                assert psnr(a[w]["images"][v], b[w]["images"][v]) > 45, (w, v)
        assert psnr(a[0]["images"]["front"], b[1]["images"]["front"]) < 35
    finally:
        dev.close()
        host.close()


def test_a_calibrated_camera_keeps_its_pinhole_at_another_aspect(tmp_path):
    """A front camera calibrated at 640x480 (fx, fy, cx, cy in pixels) rendered at 64x64: the host's OpenGL render
    scales each axis of its sensor to the image; so must the device's ray tracing (MJWarp crops a sensor of another
    aspect: before the fix the mesh camera was 19.6 dB from the host's, the splat camera's floor misplaced)."""
    text = (REPO_ASSETS / "scenes" / "pick_cube.toml").read_text()
    assert "size = [224, 224]\nfovy = 55" in text
    text = text.replace("size = [224, 224]\nfovy = 55", "size = [640, 480]\nintrinsics = [560.0, 590.0, 335.0, 228.0]")
    (tmp_path / "calibrated.toml").write_text(text)
    for mode, floor in (("mesh", 30), ("splat", 45)):
        batch = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", controller="joint", render_mode=mode,
                          image_size=SIZE, scene=str(tmp_path / "calibrated.toml"))
        try:
            obs = batch.reset({0: 1, 1: 2})
            cams = DeviceCameras(batch.physics, render_mode=mode)
            front = cams.render()["front"].numpy()
            for w in (0, 1):
                got = psnr(front[w], obs[w]["images"]["front"])
                assert got > floor, (mode, w, got)
        finally:
            batch.close()


def test_device_and_host_renders_through_one_renderer_keep_their_own_lights_and_colours():
    """The renderer DeviceSplats draws every world with is also a host renderer of world 0: a host render between two
    device renders (one set of lights and colours put on its rasterizer) leaves the next device render each world's
    own (before the fix world 1 came out in world 0's lights and colours, 27 dB), and a host render after a device
    render is the host's own."""
    batch = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", controller="joint", render_mode="splat",
                      image_size=SIZE)
    try:
        obs = batch.reset({0: 1, 1: 2})
        cams = DeviceCameras(batch.physics, render_mode="splat")
        renderer = cams.splats.renderer
        with pytest.raises(ValueError, match="DeviceSplats: camera 'side' is not a splat or hybrid camera of the "
                                             r"renderer \(not rendered\)"):  # a camera the renderer does not draw
            DeviceSplats(batch.physics, renderer, {"front": "side"})
        world0 = batch.worlds[0].data
        for where in ("first", "after a host render"):
            front = cams.render()["front"].numpy()
            for w in (0, 1):
                got = psnr(front[w], obs[w]["images"]["front"])
                assert got > 45, (where, w, got)
            got = psnr(renderer.render(world0, "front"), obs[0]["images"]["front"])
            assert got > 55, (where, got)
    finally:
        batch.close()
