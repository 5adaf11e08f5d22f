"""Tasks: registry, seeded resets, success from simulator state, and the scripted experts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dostwins.env import TwinEnv
from dostwins.tasks.base import get_task, task_ids

TASKS = ["aloha_handover", "fruits_in_basket", "pick_cube", "push_buttons", "set_plates", "stack_cube"]


def run_expert(env: TwinEnv, seed: int) -> dict:
    env.reset(seed)
    expert = env.expert()
    info = {"success": False}
    for _ in range(env.task.horizon):
        _obs, _r, terminated, truncated, info = env.step(expert.act(env))
        if terminated or truncated:
            break
    return info


def test_registry():
    assert task_ids() == TASKS
    with pytest.raises(KeyError, match="no task 'fly'"):
        get_task("fly")
    with pytest.raises(ValueError, match="runs on aloha, not 'panda'"):
        TwinEnv("aloha_handover", robot="panda", render=False)


@pytest.mark.parametrize("task", TASKS)
def test_reset_is_seed_deterministic(task):
    a, b = TwinEnv(task, render=False), TwinEnv(task, render=False)
    oa, ob = a.reset(11), b.reset(11)
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    np.testing.assert_array_equal(a.model.geom_rgba, b.model.geom_rgba)
    assert oa["prompt"] == ob["prompt"] and np.array_equal(oa["state"], ob["state"])
    b.reset(12)
    assert not np.array_equal(a.data.qpos, b.data.qpos) or a.model.geom_rgba.tolist() != b.model.geom_rgba.tolist()
    assert not a.task.success(a)  # nothing is done at reset


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_and_success_reads_the_simulator(task):
    env = TwinEnv(task, render=False)
    info = run_expert(env, seed=1)
    assert info["success"], info
    assert all(0.0 <= v <= 1.0 for v in info["progress"].values())


def test_doing_nothing_fails_and_wrong_buttons_count():
    env = TwinEnv("pick_cube", controller="joint", render=False)
    env.reset(0)
    hold = np.r_[env.scene.binding.home, 1.0]
    for _ in range(env.task.horizon):
        _o, _r, term, trunc, info = env.step(hold)
        if term or trunc:
            break
    assert trunc and not info["success"] and info["progress"]["lifted"] == 0.0
    env = TwinEnv("push_buttons", render=False)
    env.reset(0)
    env.task.presses = [env.task.order[1]]  # as if the second button had been pressed first
    assert env.task.progress(env)["wrong_press"] == 1.0 and not env.task.success(env)


def test_push_buttons_counts_real_presses():
    env = TwinEnv("push_buttons", render=False)
    env.reset(3)
    expert = env.expert()
    seen = []
    for _ in range(env.task.horizon):
        _o, _r, term, _t, _i = env.step(expert.act(env))
        seen.append(len(env.task.presses))
        if term:
            break
    assert env.task.presses == env.task.order and seen == sorted(seen)  # one press event per button


@pytest.mark.parametrize("robot", ["ur5e", "widowx"])
def test_other_arms_run_pick_cube(robot):
    assert run_expert(TwinEnv("pick_cube", robot=robot, render=False), seed=2)["success"]


EXPERT_TABLE = "expert_table.jsonl"  # the rows of the README's expert-success table, one per (task, robot)


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["default", "ur5e", "widowx"])
@pytest.mark.parametrize("task", TASKS)
def test_expert_success(task, robot, tmp_path_factory, request):
    """The README's expert table: the default robot over 50 seeds (>= 90% required), the other arms over 20 seeds
    (recorded: their experts are tuned least), with the default controller. Each row is printed and appended to
    ``EXPERT_TABLE`` in pytest's base temp folder (``pytest -m slow -k expert_success --basetemp DIR``)."""
    robots = get_task(task).robots
    name = robots[0] if robot == "default" else robot
    if name not in robots:
        pytest.skip(f"{task} runs on {', '.join(robots)}")
    env = TwinEnv(task, robot=name, render=False)
    seeds = 50 if robot == "default" else 20
    wins = sum(run_expert(env, seed)["success"] for seed in range(seeds))
    row = {"task": task, "robot": name, "controller": env.controller.name, "successes": wins, "seeds": seeds}
    print(json.dumps(row))
    root = tmp_path_factory.getbasetemp()
    if hasattr(request.config, "workerinput"):  # an xdist worker's basetemp is DIR/popen-gwN: one file in DIR
        root = root.parent
    with open(root / EXPERT_TABLE, "a") as f:
        f.write(json.dumps(row) + "\n")
    if robot == "default":
        assert wins >= 45, f"{task}: {wins}/50"
