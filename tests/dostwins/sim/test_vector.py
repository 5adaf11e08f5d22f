"""TwinVectorEnv: Gymnasium's vector API over a batch of twins, next-step autoreset, per-world seeds."""

from __future__ import annotations

import numpy as np
import pytest

from dexvla.data.imagesize import ImageSize
from dostwins.env import TwinEnv
from dostwins.sim import TwinVectorEnv


def test_vector_env_steps_resets_and_autoresets():
    env = TwinVectorEnv("pick_cube", num_envs=2, backend="mujoco", views=("front",),
                        image_size=ImageSize(height=24, width=32))
    obs, info = env.reset(seed=7)
    assert obs["images"]["front"].shape == (2, 24, 32, 3) and obs["state"].shape == (2, 7)
    assert list(info["seed"]) == [7, 8] and len(obs["prompt"]) == 2
    assert env.observation_space["state"].shape == (2, 7) and env.action_space.shape == (2, 7)
    lone = TwinEnv("pick_cube", views=("front",), image_size=ImageSize(height=24, width=32))
    np.testing.assert_array_equal(obs["images"]["front"][1], lone.reset(seed=8)["images"]["front"])
    experts = [w.expert() for w in env.batch.worlds]
    ended_at = None
    for k in range(80):
        acts = np.stack([experts[i].act(env.batch.worlds[i]) for i in range(2)])
        obs, reward, term, trunc, info = env.step(acts)
        if term[0]:
            assert reward[0] == 1.0 and info["success"][0]
            ended_at = k
            break
    assert ended_at is not None, "the expert of world 0 did not succeed"
    old_seed = info["seed"][0]
    obs, reward, term, trunc, info = env.step(acts)  # world 0 restarts: a fresh episode of a new seed
    assert reward[0] == 0.0 and not term[0] and info["seed"][0] != old_seed
    assert env.batch.worlds[0].steps == 0 and obs["state"].shape == (2, 7)
    with pytest.raises(ValueError, match=r"actions have shape \(7,\), this vector env takes \(2, 7\)"):
        env.step(acts[0])
    env.close()
