"""DexClient's execution schemes against a real server running a deterministic scripted policy: the action
sequences a robot receives, checked against references written out here step by step."""

from __future__ import annotations

import numpy as np
import pytest

from dexvla.policies.types import Observation
from dexvla.serve.client import DexClient, PolicyClient, ServerError
from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
from dexvla.serve.server import PolicyServer, ServeConfig

from .conftest import image, running

T, D = 8, 3
SPEC = ScriptedSpec(state_dim=D, horizon=T, rate=0.01, gripper_dims=[2], gripper=0.7, cameras=["front"])
S0 = np.array([0.2, -0.1, 0.0], np.float32)


def chunk(state, spec=SPEC):
    """The scripted policy's chunk, absolute: state + (k+1) rate on moving dims, the gripper value on the rest."""
    return ScriptedPolicy(spec).chunk(np.asarray(state, np.float32))


def rollout(client: DexClient, steps: int) -> list[np.ndarray]:
    """A robot that tracks the commanded action with a small, deterministic error (so chunks depend on where
    earlier ones led, and chunks requested at different steps disagree)."""
    state, out = S0.copy(), []
    client.reset()
    for t in range(steps):
        a = client.act(Observation({"front": image(8, 8)}, state, "go"))
        out.append(a)
        state = track(a, t)
    return out


def track(action, t):
    return (np.asarray(action, np.float32) + np.float32(0.004 * np.sin(3 * t + 1))).astype(np.float32)


def states_of(actions):
    return [S0] + [track(a, t) for t, a in enumerate(actions[:-1])]


def test_sync_replan():
    with running(SPEC) as server:
        got = rollout(DexClient(server.url, "sync", replan=3), 7)
    ref, state = [], S0
    for t in range(7):
        if t % 3 == 0:
            c, t0 = chunk(state), t
        ref.append(c[t - t0])
        state = track(ref[-1], t)
    np.testing.assert_allclose(got, ref, atol=1e-6)


def test_temporal_ensembling():
    with running(SPEC) as server:
        got = rollout(DexClient(server.url, "temporal", decay=0.5), 12)
    chunks = [chunk(s) for s in states_of(got)]
    for t in range(12):
        live = list(range(max(0, t - T + 1), t + 1))  # request steps whose chunk covers t, oldest first
        w = np.exp(-0.5 * np.arange(len(live)))
        want = sum(wi * chunks[t0][t - t0] for wi, t0 in zip(w, live)) / w.sum()
        np.testing.assert_allclose(got[t], want, atol=1e-5)
    assert not np.allclose(got[5], chunks[5][0])  # ensembling changed the action


def test_adaptive_ensembling():
    with running(SPEC) as server:
        got = rollout(DexClient(server.url, "adaptive", alpha=5.0), 12)
    chunks = [chunk(s) for s in states_of(got)]
    for t in range(12):
        preds = np.stack([chunks[t0][t - t0] for t0 in range(max(0, t - T + 1), t + 1)]).astype(np.float64)
        cos = np.array([p @ preds[-1] / np.linalg.norm(p) / np.linalg.norm(preds[-1]) for p in preds])
        w = np.exp(5.0 * cos)
        np.testing.assert_allclose(got[t], (w[:, None] * preds).sum(0) / w.sum(), atol=1e-5)


@pytest.mark.parametrize("delay,execute", [(2, 3), (0, 4), (3, 3)])
def test_async_blend(delay, execute):
    slow = ScriptedSpec(**{**SPEC.__dict__, "latency_s": 0.02})  # answers arrive after act() moved on
    with running(slow) as server:
        got = rollout(DexClient(server.url, "async_blend", delay=delay, execute=execute), 20)
    states = states_of(got)
    ref, plan, start, pending = [], chunk(S0), 0, None
    for t in range(20):
        if pending is not None and t - pending == delay:
            new, lo = chunk(states[pending]), pending - start
            n = min(T, T - lo) - delay
            blended = new.copy()
            blended[:delay] = plan[lo:lo + delay]
            for j in range(n):  # RTC's soft mask over the overlap
                c = (n - j) / (n + 1)
                w = c * (np.exp(c) - 1) / (np.e - 1)
                blended[delay + j] = w * plan[lo + delay + j] + (1 - w) * new[delay + j]
            plan, start, pending = blended, pending, None
        if pending is None and t - start >= execute:
            pending = t
            if delay == 0:
                plan, start, pending = chunk(states[t]), t, None
        ref.append(plan[t - start])
    np.testing.assert_allclose(got, ref, atol=1e-5)


@pytest.mark.parametrize("meaning", ["relative", "delta"])
def test_relative_and_delta_chunks_are_integrated_with_the_reported_meaning(meaning):
    spec = ScriptedSpec(**{**SPEC.__dict__, "meaning": meaning})
    with running(spec) as server:
        got = rollout(DexClient(server.url, "sync"), T)
    k = np.arange(1, T + 1, dtype=np.float32)
    steps = k * 0.01 if meaning == "relative" else np.cumsum(k * 0.01)
    want = np.stack([S0 + s for s in steps])
    want[:, 2] = 0.7  # the gripper stays absolute
    np.testing.assert_allclose(got, want, atol=1e-6)


@pytest.mark.parametrize("fault,message", [("nan", "NaN"), ("shape", "4 dims")])
def test_malformed_chunks_are_refused(fault, message):
    with running(ScriptedSpec(**{**SPEC.__dict__, "fault": fault})) as server:
        client = PolicyClient(server.url)
        with pytest.raises(ValueError, match=message):
            client.act(Observation({"front": image(8, 8)}, S0, "go"))


def test_client_errors_and_reconnect_after_a_restart():
    with running(SPEC) as server:
        port = server.port
        client = PolicyClient(server.url)
        obs = Observation({"front": image(8, 8)}, S0, "go")
        client.act(obs)
        with pytest.raises(ServerError, match="state has 2 values"):
            client.act(Observation({"front": image(8, 8)}, S0[:2], "go"))
        with pytest.raises(ValueError, match="replan must be in 1..8"):
            DexClient(client, "sync", replan=9)
        with pytest.raises(ValueError, match="execute \\+ delay"):
            DexClient(client, "async_blend", execute=6, delay=4)
    with pytest.raises(OSError):
        client.act(obs)
    again = PolicyServer(ScriptedPolicy(SPEC), ServeConfig(port=port)).start()
    try:
        chunk_, _ = client.act(obs)  # the same client object reconnects
        np.testing.assert_allclose(chunk_.actions, chunk(S0), atol=1e-6)
    finally:
        again.shutdown()
