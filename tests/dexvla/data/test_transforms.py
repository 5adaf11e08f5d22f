"""Every transform and its inverse, on hand-made arrays and on real dataset samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dexvla.data.errors import DexdataError
from dexvla.data.reader import DexdataReader
from dexvla.data.stats import compute_norm_stats
from dexvla.data.transforms import (Chunk, DeltaActions, KeyStats, Normalize, PadDims, Pipeline, chunk_episode,
                                    from_delta, pad_window, to_delta)

from .helpers import make_dataset


def test_action_rule_next_state_then_hold(tmp_path):
    r = DexdataReader(make_dataset(tmp_path / "ds", episodes=1, length=5, size=(16, 16)))
    t = r.table(0)
    assert not t.action_stored
    np.testing.assert_array_equal(t.action[:-1], t.state[1:])
    np.testing.assert_array_equal(t.action[-1], t.state[-1])


def test_stored_action_wins(tmp_path):
    r = DexdataReader(make_dataset(tmp_path / "ds", episodes=1, length=5, size=(16, 16), store_actions=True))
    t = r.table(0)
    assert t.action_stored
    assert not np.array_equal(t.action[:-1], t.state[1:])  # commanded, not the next state
    np.testing.assert_array_equal(t.action[0], np.asarray(t.line(0)["action"], dtype=np.float32))
    assert r.meta.episodes["ep_000001"]["action_source"] == "stored"


def test_chunk_pads_with_last_or_zero_and_marks_it():
    a = np.arange(12, dtype=np.float32).reshape(4, 3)
    chunk, pad = pad_window(a[2:], 4, "last")
    np.testing.assert_array_equal(chunk, [a[2], a[3], a[3], a[3]])
    np.testing.assert_array_equal(pad, [False, False, True, True])
    chunk, pad = pad_window(a[2:], 4, "zero")
    np.testing.assert_array_equal(chunk[2:], 0)
    chunks, pads = chunk_episode(a, 4, "last")
    for t in range(4):  # the episode-wide version agrees with the per-sample one
        c, p = pad_window(a[t:t + 4], 4, "last")
        np.testing.assert_array_equal(chunks[t], c)
        np.testing.assert_array_equal(pads[t], p)
    s = Chunk(4)({"actions": a[1:], "state": a[1]})
    assert s["actions"].shape == (4, 3) and s["action_is_pad"].tolist() == [False, False, False, True]
    with pytest.raises(ValueError):
        Chunk(0)
    with pytest.raises(ValueError):
        Chunk(4, pad="mirror")


def test_delta_and_relative_definitions():
    s = np.array([1.0, 2.0, 0.5], dtype=np.float32)
    a = np.array([[1.5, 2.0, 1.0], [2.0, 1.0, 0.0], [2.5, 1.0, 1.0]], dtype=np.float32)
    rel = to_delta(a, s, "relative", non_delta=[2])
    np.testing.assert_allclose(rel, [[0.5, 0, 1], [1, -1, 0], [1.5, -1, 1]])
    dlt = to_delta(a, s, "delta", non_delta=[2])
    np.testing.assert_allclose(dlt, [[0.5, 0, 1], [0.5, -1, 0], [0.5, 0, 1]])
    np.testing.assert_array_equal(to_delta(a, s, "absolute"), a)


def test_delta_matches_next_state_increments_of_derived_actions():
    """With action[t] = state[t+1], a delta chunk holds state[t+k+1] - state[t+k] (the Dexbotic delta)."""
    states = np.cumsum(np.random.default_rng(0).normal(size=(10, 4)), 0).astype(np.float32)
    actions = np.concatenate([states[1:], states[-1:]])
    chunks, _ = chunk_episode(actions, 3)
    d = to_delta(chunks, states, "delta")
    for t in range(6):
        for k in range(3):
            np.testing.assert_allclose(d[t, k], states[t + k + 1] - states[t + k], atol=1e-6)


@pytest.mark.parametrize("mode", ["absolute", "delta", "relative"])
def test_delta_round_trip_with_grippers_and_angles(mode):
    rng = np.random.default_rng(1)
    state = rng.uniform(-math.pi, math.pi, (8, 7)).astype(np.float32)
    actions = rng.uniform(-math.pi, math.pi, (8, 16, 7)).astype(np.float32)
    kw = dict(non_delta=[6], periodic=[3, 5])
    d = to_delta(actions, state, mode, **kw)
    if mode != "absolute":
        assert np.all(np.abs(d[..., [3, 5]]) <= math.pi + 1e-6)  # wrapped
        np.testing.assert_array_equal(d[..., 6], actions[..., 6])  # gripper stays absolute
    back = from_delta(d, state, mode, **kw)
    diff = back - actions
    diff[..., [3, 5]] = (diff[..., [3, 5]] + math.pi) % (2 * math.pi) - math.pi  # equal modulo 2 pi
    assert np.abs(diff).max() < 1e-4
    stage = DeltaActions(mode, [6], [3, 5])
    out = stage.inverse(stage({"actions": actions[0], "state": state[0]}))
    np.testing.assert_allclose(np.cos(out["actions"]), np.cos(actions[0]), atol=1e-4)


def make_stats(d=3):
    x = np.random.default_rng(2).normal(size=(1000, d)) * [1, 10, 0.1][:d] + [0, 5, -2][:d]
    return KeyStats(min=x.min(0), max=x.max(0), mean=x.mean(0), std=x.std(0), q01=np.quantile(x, 0.01, 0),
                    q99=np.quantile(x, 0.99, 0)), x


@pytest.mark.parametrize("method", ["quantile", "minmax", "zscore"])
def test_normalize_round_trip_and_ranges(method):
    st, x = make_stats()
    norm = Normalize({"state": st, "action": st}, method)
    s = norm({"state": x[0], "actions": x[:16]})
    if method == "minmax":
        assert s["actions"].min() >= -1 - 1e-6 and s["actions"].max() <= 1 + 1e-6
    if method == "quantile":
        ys = norm({"state": x[0], "actions": x})["actions"]
        assert np.mean(np.abs(ys) <= 1) == pytest.approx(0.98, abs=0.01)
    if method == "zscore":
        ys = norm({"state": x[0], "actions": x})["actions"]
        np.testing.assert_allclose(ys.mean(0), 0, atol=1e-4)
        np.testing.assert_allclose(ys.std(0), 1, atol=1e-4)
    back = norm.inverse({"actions": s["actions"], "state": x[0]})
    np.testing.assert_allclose(back["actions"], x[:16], rtol=1e-5, atol=1e-5)


def test_normalize_constant_dims_clip_and_errors():
    const = KeyStats(min=[2.0], max=[2.0], mean=[2.0], std=[0.0], q01=[2.0], q99=[2.0])
    norm = Normalize({"action": const}, "quantile", keys=("actions",))
    out = norm({"actions": np.full((4, 1), 2.0)})
    np.testing.assert_array_equal(out["actions"], 0)  # no division by zero
    np.testing.assert_array_equal(norm.inverse(out)["actions"], 2.0)
    st, _ = make_stats(1)
    clipped = Normalize({"action": st}, "minmax", keys=("actions",), clip=1.0)({"actions": np.array([[1e6]])})
    assert clipped["actions"][0, 0] == 1.0
    with pytest.raises(DexdataError, match="no statistics for 'state'"):
        Normalize({"action": st})
    with pytest.raises(DexdataError, match="action statistics have 1 dims, the sample's actions has 2"):
        Normalize({"action": st}, keys=("actions",))({"actions": np.zeros((3, 2))})
    with pytest.raises(ValueError, match="normalization method"):
        Normalize({"action": st}, "log", keys=("actions",))


def test_pad_dims_single_and_dual_arm_layouts():
    single = PadDims(16)({"state": np.arange(7.0), "actions": np.ones((4, 7))})
    assert single["actions"].shape == (4, 16) and single["action_dim_mask"].sum() == 7
    np.testing.assert_array_equal(single["state"][7:], 0)
    dual_index = list(range(7)) + list(range(8, 15))
    dual = PadDims(16, dual_index)({"state": np.arange(14.0), "actions": np.arange(28.0).reshape(2, 14)})
    assert dual["action_dim_mask"].tolist() == [True] * 7 + [False] + [True] * 7 + [False]
    assert dual["state"][8] == 7.0 and dual["state"][7] == 0.0
    back = PadDims(16, dual_index).inverse(dual)
    np.testing.assert_array_equal(back["actions"], np.arange(28.0).reshape(2, 14))
    np.testing.assert_array_equal(PadDims(16).inverse({"actions": single["actions"]}, source_dim=7)["actions"],
                                  np.ones((4, 7)))
    with pytest.raises(DexdataError, match="cannot place 20 dims"):
        PadDims(16)({"state": np.zeros(20), "actions": np.zeros((2, 20))})


def test_full_pipeline_inverts_on_real_samples(tmp_path):
    """Chunk -> delta -> normalize -> pad, then inverse: back to the dataset's absolute actions."""
    r = DexdataReader(make_dataset(tmp_path / "ds", episodes=2, length=30, size=(16, 16)))
    m = r.meta
    ns = compute_norm_stats(r, "delta", horizon=8, progress=False)
    pipe = Pipeline([Chunk(8), DeltaActions("delta", m.non_delta_dims, m.periodic_dims, m.periodic_range),
                     Normalize(ns.stats, "quantile"), PadDims(16)])
    assert pipe.horizon == 8
    for ep, t in [(0, 0), (0, 25), (1, 29), (1, 10)]:
        raw = r.sample(ep, t, horizon=pipe.horizon)
        out = pipe(raw)
        assert out["actions"].shape == (8, 16) and out["state"].shape == (16,)
        assert out["action_is_pad"].sum() == max(0, t + 8 - 30)
        back = pipe.inverse({"actions": out["actions"], "state": raw["state"],
                             "action_dim_mask": out["action_dim_mask"]})["actions"]
        valid = ~out["action_is_pad"]
        truth = r.table(ep).action[t:t + 8]
        diff = back[valid] - truth
        diff[:, 5] = (diff[:, 5] + math.pi) % (2 * math.pi) - math.pi  # yaw is periodic
        assert np.abs(diff).max() < 1e-4


def test_pad_dims_inverse_keeps_the_index_order_and_takes_batches():
    pad = PadDims(8, index=[3, 0, 1])
    out = pad({"state": np.array([1.0, 2.0, 3.0]), "actions": np.array([[1.0, 2.0, 3.0]])})
    assert out["actions"][0, [3, 0, 1]].tolist() == [1.0, 2.0, 3.0]
    np.testing.assert_array_equal(pad.inverse(out)["actions"], [[1.0, 2.0, 3.0]])
    plain = PadDims(8)
    batch = {"actions": np.arange(2 * 4 * 8, dtype=np.float32).reshape(2, 4, 8),
             "action_dim_mask": np.tile(np.r_[[True] * 5, [False] * 3], (2, 1))}
    assert plain.inverse(batch)["actions"].shape == (2, 4, 5)
    batch["action_dim_mask"][1, 4] = False
    with pytest.raises(DexdataError, match="mixes dim layouts"):
        plain.inverse(batch)
