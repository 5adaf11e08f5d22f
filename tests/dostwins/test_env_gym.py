"""The environment API: observations, Gymnasium's checker, rendering views, replay state."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dostwins.gym  # noqa: F401  (registers the ids)
from dexvla.data.imagesize import ImageSize
from dostwins.env import TwinEnv
from dostwins.gym import gym_id


def test_ids_are_registered():
    assert gym_id("pick_cube") == "dostwins/PickCube-v0"
    for tid in ("PickCube", "StackCube", "FruitsInBasket", "SetPlates", "PushButtons", "AlohaHandover"):
        assert f"dostwins/{tid}-v0" in gym.registry


@pytest.mark.parametrize("gid, kw", [("dostwins/PickCube-v0", {}), ("dostwins/AlohaHandover-v0", {}),
                                     ("dostwins/StackCube-v0", {"robot": "widowx", "controller": "joint"})])
def test_gymnasium_env_checker_passes(gid, kw):
    env = gym.make(gid, image_size=ImageSize(height=40, width=48), **kw)
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=4)
    assert env.observation_space.contains(obs) and isinstance(info["prompt"], str)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and "success" in info and "progress" in info
    assert env.render().shape == (40, 48, 3)
    env.close()


def test_observation_views_and_sizes():
    env = TwinEnv("aloha_handover", image_size=ImageSize(height=48, width=64))
    obs = env.reset(0)
    assert set(obs["images"]) == {"top", "left_wrist", "right_wrist"}
    assert all(im.shape == (48, 64, 3) and im.dtype == np.uint8 for im in obs["images"].values())
    assert obs["state"].shape == (14,) and obs["state"].dtype == np.float32
    assert len(env.controller.state_names()) == 14 and env.controller.state_names()[6] == "left/gripper"
    with pytest.raises(KeyError, match="no view 'side'"):
        TwinEnv("pick_cube", views=("side",))


def test_images_change_with_the_scene():
    env = TwinEnv("pick_cube", image_size=ImageSize(height=64, width=64))
    a = env.reset(0)["images"]["front"]
    b = env.reset(1)["images"]["front"]
    assert a.std() > 10 and np.abs(a.astype(int) - b).mean() > 0.5  # another layout/colour/light


def test_sim_state_holds_what_replay_needs():
    env = TwinEnv("stack_cube", render=False)
    env.reset(0)
    s = env.sim_state()
    assert len(s["qpos"]) == env.model.nq and len(s["qvel"]) == env.model.nv and len(s["ctrl"]) == env.model.nu
    assert set(s["objects"]) == {"cube_a", "cube_b"} and len(s["ee"][0]) == 7
    # restoring the recorded state reproduces the next steps exactly
    expert = env.expert()
    for _ in range(12):
        env.step(expert.act(env))
    s = env.sim_state()
    actions = []
    for _ in range(5):
        a = expert.act(env)
        actions.append(a)
        env.step(a)
    after = env.data.qpos.copy()
    replay = TwinEnv("stack_cube", render=False)
    replay.reset(0)
    replay.set_sim_state(s)
    for a in actions:
        replay.step(a)
    np.testing.assert_array_equal(replay.data.qpos, after)


def test_a_restored_state_renders_its_recorded_frame_and_state_exactly():
    """The images and state a step returns describe the physics state it leaves (not one substep before), so
    restoring a recorded state reproduces the recorded observation bit for bit."""
    env = TwinEnv("pick_cube", image_size=ImageSize(height=48, width=64), views=("front", "wrist"))
    env.reset(3)
    expert = env.expert()
    for _ in range(6):
        obs, *_ = env.step(expert.act(env))
    s = env.sim_state()
    replay = TwinEnv("pick_cube", image_size=ImageSize(height=48, width=64), views=("front", "wrist"))
    replay.reset(3)
    replay.set_sim_state(s)
    again = replay.observation()
    np.testing.assert_array_equal(again["state"], obs["state"])
    for view in ("front", "wrist"):
        np.testing.assert_array_equal(again["images"][view], obs["images"][view], err_msg=view)


def test_depth_views():
    env = TwinEnv("pick_cube", image_size=ImageSize(height=48, width=64), depth=True)
    obs = env.reset(0)
    d = obs["depths"]["front"]
    assert d.shape == (48, 64) and d.dtype == np.float32
    assert 0.3 < float(np.median(d)) < 1.5  # the table, about a metre from the overhead camera


def test_task_state_travels_with_the_sim_state():
    env = TwinEnv("push_buttons", render=False)
    env.reset(2)
    expert = env.expert()
    while not env.task.presses:
        env.step(expert.act(env))
    s = env.sim_state()
    assert s["task"]["presses"] == env.task.presses
    other = TwinEnv("push_buttons", render=False)
    other.reset(2)
    other.set_sim_state(s)
    assert other.task.presses == env.task.presses and other.task.success(other) == env.task.success(env)


def test_one_default_controller_everywhere():
    """The env, the Gymnasium env, collection and evaluation (a policy naming none) all default to the
    registry's DEFAULT_CONTROLLER, ee_abs: absolute targets, which the training side differences itself."""
    from dexvla.policies.types import PolicyInfo
    from dostwins.collect import CollectConfig
    from dostwins.eval.callback import TwinEvalCallback
    from dostwins.eval.runner import EvalConfig, twin_setup
    from dostwins.robots.controllers import DEFAULT_CONTROLLER

    assert DEFAULT_CONTROLLER == "ee_abs"
    assert TwinEnv("pick_cube", render=False).controller.name == DEFAULT_CONTROLLER
    env = gym.make("dostwins/PickCube-v0", image_size=ImageSize(height=24, width=32))
    env.reset(seed=0)
    assert env.unwrapped.env.controller.name == DEFAULT_CONTROLLER and env.render().shape == (24, 32, 3)
    env.close()
    assert CollectConfig(task="pick_cube").controller == DEFAULT_CONTROLLER
    info = PolicyInfo(policy="p", model="m", action_dim=7, state_dim=7, horizon=4, meaning="absolute",
                      gripper_dims=[6], cameras=["front"], image_size=[32, 32])
    assert twin_setup(info).controller == DEFAULT_CONTROLLER
    # the callback's evaluation settings are EvalConfig's, but for what it sets itself
    assert TwinEvalCallback().config == EvalConfig(episodes=5, video=False)


def test_sizes_are_image_sizes_not_pairs_of_a_guessed_order():
    env = TwinEnv("pick_cube", image_size=ImageSize(width=64, height=48), views=("front",))
    assert env.views["front"][1] == ImageSize(height=48, width=64) and env.reset(0)["images"]["front"].shape == (
        48, 64, 3)
    with pytest.raises(TypeError, match=r"image_size: expected ImageSize\(height=\.\.\., width=\.\.\.\), got \(64, "
                                        r"48\)"):
        TwinEnv("pick_cube", image_size=(64, 48), render=False)
