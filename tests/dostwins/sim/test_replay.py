"""GraphReplay on Warp's CPU device (Warp captures there too): which calls run the launches, which capture, which
replay, per key; and with graphs off, every call runs them."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import warp as wp

from dostwins.sim.replay import GraphReplay

pytestmark = pytest.mark.xdist_group("mjwarp")


@wp.kernel
def add_one(a: wp.array[int]) -> None:
    a[wp.tid()] += 1


def _counting(arr: wp.array) -> tuple[list[int], Callable[[], None]]:
    calls = [0]

    def launches() -> None:
        calls[0] += 1
        wp.launch(add_one, dim=arr.shape[0], inputs=[arr], device=arr.device)

    return calls, launches


def test_first_call_runs_second_captures_later_ones_replay_per_key():
    replay = GraphReplay("cpu")
    a, b = wp.zeros(2, dtype=int, device="cpu"), wp.zeros(2, dtype=int, device="cpu")
    calls_a, run_a = _counting(a)
    calls_b, run_b = _counting(b)
    expected = [(1, None), (2, "a"), (2, "a")]  # python calls after each run, captured keys
    for n, (calls, key) in enumerate(expected, start=1):
        replay.run("a", run_a)
        assert calls_a[0] == calls, f"call {n}: the launches ran {calls_a[0]} times"
        assert set(replay.graphs) == ({key} if key else set()), f"call {n}"
        assert a.numpy().tolist() == [n, n], f"call {n}: every call advances the array once"
    for n in (1, 2, 3):  # another key: its own run, capture, replay; the first key's graph kept
        replay.run("b", run_b)
        assert b.numpy().tolist() == [n, n]
    assert calls_b[0] == 2 and set(replay.graphs) == {"a", "b"}
    replay.run("a", run_a)
    assert calls_a[0] == 2 and a.numpy().tolist() == [4, 4]


def test_graphs_off_runs_every_call():
    replay = GraphReplay("cpu", enabled=False)
    a = wp.zeros(3, dtype=int, device="cpu")
    calls, run = _counting(a)
    for _ in range(3):
        replay.run(0, run)
    assert calls[0] == 3 and a.numpy().tolist() == [3, 3, 3] and not replay.graphs
