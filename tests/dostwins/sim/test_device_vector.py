"""DeviceVectorEnv (dostwins/sim/device_vector.py): Gymnasium's vector API wholly on the mjwarp device (Warp's CPU
here, torch CPU tensors): the same states and images as the host batch stepped by the same actions, an expert's
success as reward and termination, same-step autoreset at the horizon with the final state kept, per-world seeds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dexvla.data.imagesize import ImageSize
from dostwins.replay.metrics import psnr as _psnr
from dostwins.sim import DeviceVectorEnv, TwinBatch
from dostwins.tasks.batched_expert import ExpertBatch

pytestmark = pytest.mark.xdist_group("mjwarp")  # one worker compiles and caches the kernels

SIZE = ImageSize(height=32, width=40)


def test_device_vector_env_steps_as_the_host_batch_and_the_expert_succeeds():
    env = DeviceVectorEnv("pick_cube", num_envs=2, device="cpu", controller="joint", image_size=SIZE)
    ref = TwinBatch("pick_cube", 2, backend="mjwarp", device="cpu", controller="joint", image_size=SIZE)
    try:
        obs, info = env.reset(seed=7)
        host = ref.reset({0: 7, 1: 8})
        assert list(info["seed"]) == [7, 8] and obs["prompt"] == (host[0]["prompt"], host[1]["prompt"])
        assert isinstance(obs["state"], torch.Tensor) and obs["images"]["wrist"].shape == (2, 32, 40, 3)
        assert env.observation_space["state"].shape == (2, 8) and env.action_space.shape == (2, 8)
        experts = ExpertBatch(ref.worlds)
        experts.begin(0)
        experts.begin(1)
        for k in range(80):
            for w in (0, 1):
                np.testing.assert_allclose(obs["state"][w].numpy(), host[w]["state"], atol=1e-5)
                for v, img in obs["images"].items():
                    assert _psnr(img[w].numpy(), host[w]["images"][v]) > 24, (k, w, v)  # 32x40: lit edges weigh
            actions, _ = experts.act([0, 1])
            before, snap = obs, {"state": obs["state"].clone(), "wrist": obs["images"]["wrist"].clone()}
            obs, reward, term, trunc, info = env.step(torch.from_numpy(np.stack([actions[0], actions[1]])))
            out = ref.step(actions)
            host = {w: out[w][0] for w in (0, 1)}
            # what a step returned stays as it was (copies, not the device step's arrays)
            assert torch.equal(before["state"], snap["state"]) and torch.equal(before["images"]["wrist"], snap["wrist"])
            if term[0]:
                break
        assert term[0] and reward[0] == 1.0 and info["success"][0] and not trunc[0], k
        assert out[0][4]["success"]  # the host world succeeded at the same step
        assert info["seed"][0] != 7  # world 0 started over within that step
        np.testing.assert_allclose(info["final_state"][0].numpy(), out[0][0]["state"], atol=1e-5)
    finally:
        env.close()
        ref.close()


def test_device_vector_env_truncates_and_resets_in_the_same_step():
    env = DeviceVectorEnv("pick_cube", num_envs=2, device="cpu", controller="joint", images=False, horizon=3)
    try:
        obs, _ = env.reset(seed=1)
        assert "images" not in obs and "images" not in env.single_observation_space.spaces
        hold = obs["state"].clone()
        hold[:, 0] += 0.2
        for _ in range(2):
            obs, reward, term, trunc, info = env.step(hold)
            assert not trunc.any() and not term.any()
        obs, reward, term, trunc, info = env.step(hold)
        assert trunc.all() and not term.any() and (reward == 0).all()
        assert (info["final_state"][:, 0] - obs["state"][:, 0]).abs().min() > 0.05  # the final state, then home
        assert list(info["seed"]) != [1, 2] and (info["steps"] == 3).all()
        fresh = [env.batch.worlds[w].controller.state(env.batch.worlds[w].data) for w in (0, 1)]
        np.testing.assert_array_equal(obs["state"].numpy(), fresh)  # the new episodes' first states
        bad = hold.clone()
        bad[1, 0] = float("nan")
        obs, reward, term, trunc, info = env.step(bad)
        assert term.tolist() == [False, True] and reward.tolist() == [0.0, 0.0]
        with pytest.raises(ValueError, match="actions of shape"):
            env.step(hold[:1])
        with pytest.raises(ValueError, match="pass images=True/False, not render"):
            DeviceVectorEnv("pick_cube", 1, device="cpu", render=True)
    finally:
        env.close()
