"""TwinBatch on the mujoco backend: each world is a lone TwinEnv's episode, bit for bit; layouts stay per world."""

from __future__ import annotations

import numpy as np
import pytest

from dostwins.env import TwinEnv
from dostwins.sim import TwinBatch
from dostwins.sim.layout import LAYOUT_FIELDS, copy_layout

from .parity import batch_episodes, cpu_episode


@pytest.mark.parametrize("task,controller", [("pick_cube", "ee_abs"), ("push_buttons", "ee_delta")])
def test_mujoco_batch_worlds_equal_lone_twins(task, controller):
    seeds = [3, 4]
    batch = TwinBatch(task, 2, backend="mujoco", render=False, controller=controller)
    got = batch_episodes(batch, seeds, steps=25)
    for seed, g in zip(seeds, got, strict=True):
        ref = cpu_episode(task, seed, steps=25, controller=controller)
        assert np.array_equal(ref.arm, g.arm) and np.array_equal(ref.objects, g.objects), (task, seed)


def test_reset_changes_only_the_layout_fields():
    """A world's model differs from another's only in the fields a batched backend holds per world."""
    a, b = TwinEnv("set_plates", render=False), TwinEnv("set_plates", render=False)
    a.reset(seed=1)
    b.reset(seed=2)
    differ = set()
    for name in dir(a.model):
        va = getattr(a.model, name, None)
        if isinstance(va, np.ndarray) and not np.array_equal(va, getattr(b.model, name)):
            differ.add(name)
    assert differ and differ <= set(LAYOUT_FIELDS), differ - set(LAYOUT_FIELDS)
    copy_layout(a.model, b.model)
    assert all(np.array_equal(getattr(a.model, f), getattr(b.model, f)) for f in LAYOUT_FIELDS)


def test_shared_renderer_draws_each_world_in_its_own_layout():
    batch = TwinBatch("pick_cube", 2, backend="mujoco", views=("front",), render_mode="mesh")
    obs = batch.reset({0: 0, 1: 1})
    lone = TwinEnv("pick_cube", views=("front",), render_mode="mesh")
    for i, seed in ((0, 0), (1, 1)):
        ref = lone.reset(seed=seed)["images"]["front"]
        assert np.array_equal(obs[i]["images"]["front"], ref), i
    assert not np.array_equal(obs[0]["images"]["front"], obs[1]["images"]["front"])


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="backend 'bullet'"):
        TwinBatch("pick_cube", 1, backend="bullet", render=False)
    with pytest.raises(ValueError, match="TwinBatch.worlds must be >= 1"):
        TwinBatch("pick_cube", 0, render=False)
