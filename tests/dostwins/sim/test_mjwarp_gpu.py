"""The mjwarp backend on a CUDA GPU: every task's expert episode as world 0 against MuJoCo C, with CUDA graphs;
the device checks and DeviceStep (tests/dostwins/sim/test_device_step.py) on the GPU; every world's mesh and splat
cameras rendered there against the host's render of each world (tests/dostwins/sim/test_device_splats.py)."""

from __future__ import annotations

import numpy as np
import pytest

from dostwins.sim import TwinBatch
from dostwins.sim.device_cameras import DeviceCameras

from .parity import assert_parity, batch_episodes, cpu_episode
from .test_device_splats import SIZE, _compare
from .test_device_step import assert_checks_agree, assert_step_matches
from .test_mjwarp import TASKS

pytestmark = pytest.mark.gpu


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("controller", ["joint", "ee_abs"])
def test_expert_episode_on_the_gpu_matches_mujoco_c(task, controller):
    seeds = [0, 1, 2, 3]
    batch = TwinBatch(task, len(seeds), backend="mjwarp", device="cuda", render=False, controller=controller)
    assert batch.physics.device.is_cuda and batch.physics.graph
    got = batch_episodes(batch, seeds)
    assert batch.physics.replay.graphs, "no control period was replayed from a CUDA graph"
    for seed, g in zip(seeds, got, strict=True):
        assert_parity(cpu_episode(task, seed, controller=controller), g, task, f"{task} {controller} seed {seed}")


@pytest.mark.parametrize("task", TASKS)
def test_device_checks_on_the_gpu_agree_with_the_host_task(task):
    assert_checks_agree(task, device="cuda")


@pytest.mark.parametrize(("task", "controller"), [("pick_cube", "joint"), ("push_buttons", "joint"),
                                                  ("pick_cube", "ee_abs"), ("pick_cube", "ee_delta")])
def test_device_step_on_the_gpu_matches_the_batch_step(task, controller):
    assert_step_matches(task, device="cuda", controller=controller)


@pytest.mark.parametrize(("mode", "floor"), [("mesh", 30), ("splat", 45)])
def test_device_cameras_on_the_gpu_are_the_host_renders_of_each_world(mode, floor):
    batch = TwinBatch("pick_cube", 3, backend="mjwarp", device="cuda", controller="joint", render_mode=mode,
                      image_size=SIZE)
    try:
        obs = batch.reset({0: 1, 1: 2, 2: 0})
        cams = DeviceCameras(batch.physics, render_mode=mode)
        assert cams.physics.device.is_cuda
        _compare(cams, obs, [0, 1, 2], floor, mode)
    finally:
        batch.close()


def test_device_images_stay_on_the_gpu():
    """TwinBatch(device_images=True): each observation's images are CUDA tensors, the device render the host copies of
    a batch without it hold."""
    kw = dict(controller="joint", image_size=SIZE, cameras_on_device=True)
    dev = TwinBatch("pick_cube", 2, backend="mjwarp", device="cuda", device_images=True, **kw)
    host = TwinBatch("pick_cube", 2, backend="mjwarp", device="cuda", **kw)
    try:
        a, b = dev.reset({0: 4, 1: 5}), host.reset({0: 4, 1: 5})
        for w in (0, 1):
            for v, img in a[w]["images"].items():
                assert img.is_cuda and np.array_equal(img.cpu().numpy(), b[w]["images"][v]), (w, v)
    finally:
        dev.close()
        host.close()
