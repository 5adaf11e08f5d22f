"""Real-time chunking served: a pi0 checkpoint announces ``rtc``, ``/v1/act`` takes the executing chunk's prefix, the
sampler inpaints the new chunk from it, and the light client's ``rtc`` scheme executes a prefix that stays continuous
across chunk boundaries under an inference delay, where chunks sampled without the prefix jump."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dexvla.policies.runtime import Policy
from dexvla.policies.types import Observation
from dexvla.serve.client import DexClient, PolicyClient, ServerError
from dexvla.serve.server import PolicyServer, ServeConfig

from ...checkpoints import train_tiny_checkpoint

DELAY, EXECUTE = 2, 1


@pytest.fixture(scope="module")
def pi0_checkpoint(tmp_path_factory):
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return train_tiny_checkpoint(tmp_path_factory.mktemp("pi0"), policy="pi0", steps=2)
    finally:
        torch.set_num_threads(n)


def observation(policy: Policy, t: int, prefix: np.ndarray | None = None, delay: int = 0) -> Observation:
    rng = np.random.default_rng(t)
    images = {name: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for name in policy.cameras}
    state = np.linspace(0.0, 0.6, policy.dataset.state_dim, dtype=np.float32) + 0.01 * t
    return Observation(images, state, "pick up the cube", step=t, prefix=prefix, delay=delay)


def test_the_sampler_freezes_the_delayed_prefix(pi0_checkpoint):
    policy = Policy.from_checkpoint(pi0_checkpoint, device="cpu")
    assert policy.info().rtc
    old = policy.act(observation(policy, 0)).actions
    ahead = old[EXECUTE:]  # what the robot will still execute of the old chunk from step EXECUTE on
    free = policy.act(observation(policy, EXECUTE)).actions
    guided = policy.act(observation(policy, EXECUTE, prefix=ahead, delay=DELAY)).actions
    moving = [d for d in range(old.shape[1]) if d not in policy.gripper_dims]
    gap_free = np.abs(free[:DELAY, moving] - ahead[:DELAY, moving]).mean()
    gap = np.abs(guided[:DELAY, moving] - ahead[:DELAY, moving]).mean()
    assert gap < 0.3 * gap_free, (gap, gap_free)


def test_the_rtc_scheme_keeps_the_executed_actions_continuous_over_http(pi0_checkpoint):
    server = PolicyServer(Policy.from_checkpoint(pi0_checkpoint, device="cpu"), ServeConfig(port=0)).start()
    try:
        policy = server.app.policy
        client = PolicyClient(server.url)
        assert client.info().rtc
        dex = DexClient(client, "rtc", execute=EXECUTE, delay=DELAY)
        gaps, switches, plan = [], 0, None
        for t in range(9):
            dex.act(observation(policy, t))
            now = dex.plans[0]
            if plan is not None and now is not plan:  # the new chunk took over: its frozen prefix vs the old plan's
                lo = now.start - plan.start
                gaps.append(np.abs(now.actions[:DELAY] - plan.actions[lo:lo + DELAY]).mean())
                switches += 1
            plan = now
        assert switches >= 2
        if dex.pending is not None:  # the background request still out: the client is one connection
            dex.pending.result()
        # the same switches without the prefix: what a chunk sampled afresh would have jumped by
        free = [np.abs(client.act(observation(policy, s))[0].actions[:DELAY] -
                       policy.act(observation(policy, s - EXECUTE)).actions[EXECUTE:EXECUTE + DELAY]).mean()
                for s in (EXECUTE, 2 * EXECUTE + DELAY)]
        assert max(gaps) < 0.3 * min(free), (gaps, free)
        bad = observation(policy, 0, prefix=np.zeros((99, policy.dataset.action_dim), np.float32), delay=1)
        with pytest.raises(ServerError, match=r"field 'prefix' is 99 x 7: at most 4 rows"):
            client.act(bad)
        client.close()
    finally:
        server.shutdown()
