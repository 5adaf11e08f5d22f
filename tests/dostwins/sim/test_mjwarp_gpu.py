"""The mjwarp backend on a CUDA GPU: every task's expert episode as world 0 against MuJoCo C, with CUDA graphs."""

from __future__ import annotations

import pytest

from dostwins.sim import TwinBatch

from .parity import assert_parity, batch_episodes, cpu_episode
from .test_mjwarp import TASKS

pytestmark = pytest.mark.gpu


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("controller", ["joint", "ee_abs"])
def test_expert_episode_on_the_gpu_matches_mujoco_c(task, controller):
    seeds = [0, 1, 2, 3]
    batch = TwinBatch(task, len(seeds), backend="mjwarp", device="cuda", render=False, controller=controller)
    assert batch.physics.device.is_cuda and batch.physics.graph
    got = batch_episodes(batch, seeds)
    assert batch.physics._graphs, "no control period was replayed from a CUDA graph"
    for seed, g in zip(seeds, got, strict=True):
        assert_parity(cpu_episode(task, seed, controller=controller), g, task, f"{task} {controller} seed {seed}")
