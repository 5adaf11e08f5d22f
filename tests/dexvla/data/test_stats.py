"""Streaming statistics against numpy, norm_stats.json on disk, and `dexvla data stats`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dexvla.cli import main
from dexvla.data.errors import DexdataError
from dexvla.data.reader import DexdataReader
from dexvla.data.stats import NormStats, RunningStats, compute_norm_stats
from dexvla.data.transforms import chunk_episode, to_delta

from .helpers import make_dataset


def check_against_numpy(rs: RunningStats, x: np.ndarray) -> None:
    st = rs.result()
    np.testing.assert_array_equal(st.min, x.min(0))
    np.testing.assert_array_equal(st.max, x.max(0))
    np.testing.assert_allclose(st.mean, x.mean(0), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(st.std, x.std(0), rtol=1e-8, atol=1e-12)
    if rs.exact:
        np.testing.assert_allclose(st.q01, np.quantile(x, 0.01, axis=0), rtol=1e-12)
        np.testing.assert_allclose(st.q99, np.quantile(x, 0.99, axis=0), rtol=1e-12)
        return
    width = rs.bin_width
    assert np.all(width <= 4 * (x.max(0) - x.min(0)) / rs.bins + 1e-9)  # the range grew by doublings at most
    xs, n = np.sort(x, axis=0), len(x)
    for q, got in ((0.01, st.q01), (0.99, st.q99)):
        # a rank estimate: between the order statistics around rank q*n, give or take one bin
        lo = xs[max(int(np.floor(q * n)) - 1, 0)] - width
        hi = xs[min(int(np.ceil(q * n)), n - 1)] + width
        assert np.all((lo <= got) & (got <= hi)), (q, lo, got, hi)


@pytest.mark.parametrize("exact_limit", [100_000, 600])
def test_running_stats_match_numpy_while_the_range_grows_both_ways(exact_limit):
    rng = np.random.default_rng(0)
    # batches start narrow and widen to the left and the right; one dim has a huge offset, one is skewed
    parts = [rng.normal(0, s, (500, 3)) + [1e4, 0, 0] for s in (0.01, 0.1, 1.0, 10.0)]
    parts.append(rng.exponential(5.0, (700, 3)) * [1, 1, -1])
    x = np.concatenate(parts)
    rs = RunningStats(exact_limit=exact_limit)
    for p in parts:
        for chunk in np.array_split(p, 3):
            rs.update(chunk)
    assert rs.count == len(x) and rs.exact == (exact_limit > len(x))
    check_against_numpy(rs, x)


def test_running_stats_constant_and_bad_input():
    rs = RunningStats()
    rs.update(np.full((10, 2), 3.0))
    st = rs.result()
    assert st.std.tolist() == [0.0, 0.0] and st.q01.tolist() == [3.0, 3.0] and st.q99.tolist() == [3.0, 3.0]
    with pytest.raises(ValueError, match="expected 2 dims"):
        rs.update(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="no data"):
        RunningStats().result()


@pytest.mark.parametrize("mode, horizon", [("absolute", 1), ("delta", 4), ("relative", 8)])
def test_dataset_stats_equal_brute_force(tmp_path, mode, horizon):
    r = DexdataReader(make_dataset(tmp_path / "ds", episodes=3, length=25, size=(16, 16)))
    ns = compute_norm_stats(r, mode, horizon, progress=False)
    m = r.meta
    acts, states = [], []
    for ep in range(r.num_episodes):
        t = r.table(ep)
        chunks, pad = chunk_episode(t.action, horizon)
        acts.append(to_delta(chunks, t.state, mode, m.non_delta_dims, m.periodic_dims)[~pad])
        states.append(t.state)
    a, s = np.concatenate(acts).astype(np.float64), np.concatenate(states).astype(np.float64)
    assert len(a) == sum(25 - k for k in range(horizon)) * 3
    for key, x in (("action", a), ("state", s)):
        st = ns.stats[key]
        np.testing.assert_allclose(st.mean, x.mean(0), atol=1e-9)
        np.testing.assert_allclose(st.std, x.std(0), atol=1e-9)
        np.testing.assert_array_equal(st.min, x.min(0))
        np.testing.assert_allclose(st.q01, np.quantile(x, 0.01, axis=0), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(st.q99, np.quantile(x, 0.99, axis=0), rtol=1e-12, atol=1e-15)
    assert ns.source["frames"] == 75 and not ns.source["sampled"]
    assert (ns.action_mode, ns.horizon, ns.non_delta_dims) == (mode, horizon, [6])


def test_large_datasets_use_a_seeded_sample(tmp_path):
    r = DexdataReader(make_dataset(tmp_path / "ds", episodes=6, length=10, size=(16, 16)))
    a = compute_norm_stats(r, max_frames=25, seed=3, progress=False)
    b = compute_norm_stats(r, max_frames=25, seed=3, progress=False)
    assert a.source["sampled"] and a.source["seed"] == 3 and a.source["frames"] == 30
    assert a.source["total_frames"] == 60 and a.to_json() == b.to_json()


def test_norm_stats_file_round_trip_and_errors(tmp_path):
    r = DexdataReader(make_dataset(tmp_path / "ds", episodes=2, length=8, size=(16, 16)))
    ns = compute_norm_stats(r, "delta", 4, progress=False)
    ns.save(tmp_path / "norm_stats.json")
    back = NormStats.load(tmp_path)
    assert back.to_json() == ns.to_json()
    data = json.loads((tmp_path / "norm_stats.json").read_text())
    assert set(data["norm_stats"]["action"]) == {"min", "max", "mean", "std", "q01", "q99"}
    assert data["method"] == "quantile" and data["action_mode"] == "delta"
    del data["norm_stats"]["action"]["q99"]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(DexdataError, match=r"bad\.json: norm_stats\.action lacks q99"):
        NormStats.load(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(DexdataError, match="norm stats is not valid JSON"):
        NormStats.load(tmp_path / "bad.json")
    with pytest.raises(DexdataError, match="missing: run `dexvla data stats"):
        NormStats.load(tmp_path / "nothing.json")


def test_cli_writes_norm_stats(tmp_path, capsys):
    root = make_dataset(tmp_path / "ds", episodes=2, length=8, size=(16, 16))
    assert main(["data", "stats", str(root), "--action-mode", "relative", "--horizon", "4"]) == 0
    assert "wrote" in capsys.readouterr().out
    ns = NormStats.load(root / "norm_stats.json")
    assert ns.action_mode == "relative" and ns.horizon == 4
    assert main(["data", "stats", str(tmp_path / "missing")]) == 2
    assert "error: " in capsys.readouterr().err


def test_norm_stats_must_say_what_they_describe(tmp_path):
    st = {"min": [0], "max": [1], "mean": [0.5], "std": [0.1], "q01": [0], "q99": [1]}
    (tmp_path / "n.json").write_text(json.dumps({"norm_stats": {"action": st}}))
    with pytest.raises(DexdataError, match="lacks method, action_mode, horizon"):
        NormStats.load(tmp_path / "n.json")
    (tmp_path / "n.json").write_text(json.dumps({"norm_stats": {"action": st}, "method": "quantile",
                                                 "action_mode": "delta", "horizon": "x"}))
    with pytest.raises(DexdataError, match="horizon must be a positive integer"):
        NormStats.load(tmp_path / "n.json")


def test_stats_of_nothing_is_an_error(tmp_path, capsys):
    root = make_dataset(tmp_path / "ds", episodes=1, length=4, size=(16, 16))
    assert main(["data", "stats", str(root), "--max-frames", "0"]) == 2
    assert "max_frames: must be >= 1" in capsys.readouterr().err


def _delta_dataset(root, meaning: str = "delta"):
    """Actions stored as per-step deltas (what `dostwins collect --controller ee_delta` records), and said so."""
    from dexvla.data.meta import DatasetMeta
    from dexvla.data.writer import DexdataWriter

    meta = DatasetMeta(fps=10, cameras=[], state_names=["x", "gripper"], action_names=["dx", "gripper"],
                       non_delta_dims=[1], extra={"action_meaning": meaning})
    with DexdataWriter(root, meta) as w:
        with w.episode(prompt="push") as ep:
            for t in range(8):
                ep.add_frame(images={}, state=[0.1 * t, 1.0], action=[0.1, 1.0])
    return root


@pytest.mark.parametrize("meaning,described", [("delta", "per-step changes of the state"),
                                                 ("relative", "offsets from the frame's state"),
                                                 ("command", "commands in their own space, not states")])
def test_actions_that_are_not_absolute_targets_are_never_differenced(tmp_path, capsys, meaning, described):
    root = _delta_dataset(tmp_path / "ds", meaning)
    r = DexdataReader(root)
    assert r.meta.action_meaning == meaning
    for mode in ("delta", "relative"):
        with pytest.raises(DexdataError, match=rf"meta\.json: action_meaning is '{meaning}' \(the actions are "
                                               rf"{described}\): action mode '{mode}' would difference them against "
                                               r"the state.*; use action mode auto or absolute"):
            compute_norm_stats(r, mode, horizon=4, progress=False)
    ns = compute_norm_stats(r, "auto", horizon=4, progress=False)  # auto: the actions as they are
    assert ns.action_mode == "absolute"
    np.testing.assert_allclose(ns.stats["action"].q99[0], 0.1, rtol=1e-6)  # as stored, not differences
    assert main(["data", "stats", str(root), "--action-mode", "delta"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {root / 'meta.json'}: action_meaning is '{meaning}'") and err.count("\n") == 1
    assert not (root / "norm_stats.json").exists()
    assert main(["data", "stats", str(root), "--horizon", "4"]) == 0  # the default --action-mode auto
    assert "absolute actions over 4 steps" in capsys.readouterr().out
    assert NormStats.load(root).action_mode == "absolute"
    # a delta-mode file left in the dataset from before (what an Exp would reuse) is refused when read
    NormStats(stats=ns.stats, action_mode="delta", horizon=4).save(root / "norm_stats.json")
    with pytest.raises(DexdataError, match=rf"norm_stats\.json: action_meaning is '{meaning}' .*action mode 'delta'"):
        NormStats.load(root)


def test_auto_differences_absolute_targets_and_the_stored_actions_are_described_too(tmp_path):
    root = _delta_dataset(tmp_path / "ds", "absolute")
    r = DexdataReader(root)
    ns = compute_norm_stats(r, "auto", horizon=4, progress=False)
    assert ns.action_mode == "delta"
    stored = ns.stats["stored_action"]  # one per frame, as stored: every action is [0.1, 1.0]
    np.testing.assert_allclose(stored.mean, [0.1, 1.0], rtol=1e-6)
    np.testing.assert_allclose(stored.std, [0.0, 0.0], atol=1e-6)


def test_an_unknown_action_meaning_is_refused_naming_the_field(tmp_path):
    root = _delta_dataset(tmp_path / "ds")
    data = json.loads((root / "meta.json").read_text())
    (root / "meta.json").write_text(json.dumps({**data, "action_meaning": "deltas"}))
    with pytest.raises(DexdataError, match=r"meta\.json: action_meaning must be one of absolute, delta, relative, "
                                           r"command \(what the stored actions are\), got 'deltas'"):
        DexdataReader(root)
