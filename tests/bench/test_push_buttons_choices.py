"""bench/push_buttons_choices.py: a real (two-step) MemoryVLA checkpoint trained on push_buttons demos is asked
along an expert episode; the expert's own actions, scored the same way, mostly name the button the task asks next
(the metric's ceiling: what fails if the answer or the choice is read wrong), and bad arguments are refused."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from dostwins.tasks.library import PushButtons
from tests.checkpoints import train_tiny_checkpoint
from tests.twins import collect_twin

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "push_buttons_choices.py"


def _load():
    spec = importlib.util.spec_from_file_location("push_buttons_choices", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_experts_choices_name_the_next_button(tmp_path, capsys):
    data = collect_twin(tmp_path / "push", task="push_buttons", episodes=2, size=32)
    checkpoint = train_tiny_checkpoint(tmp_path, policy="memvla", steps=2, dataset=data)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        bench = _load()
        out = tmp_path / "choices.json"
        assert bench.main([str(checkpoint), "--episodes", "1", "--every", "4", "--size", "32", "--json", str(out)]) == 0
        forgot = tmp_path / "forgot.json"
        assert bench.main([str(checkpoint), "--episodes", "1", "--every", "4", "--size", "32", "--forget",
                           "--json", str(forgot)]) == 0
        probed = tmp_path / "probe.json"
        assert bench.main([str(checkpoint), "--probe", "12", "--episodes", "3", "--size", "32",
                           "--json", str(probed)]) == 0
        closed = tmp_path / "closed.json"
        assert bench.main([str(checkpoint), "--episodes", "1", "--every", "4", "--size", "32", "--closed-loop",
                           "--json", str(closed)]) == 0
    finally:
        torch.set_num_threads(threads)
    result = json.loads(out.read_text())
    printed = capsys.readouterr().out
    assert out.read_text().rstrip() in printed and forgot.read_text().rstrip() in printed  # printed as written
    stages = result["by_presses_done"]
    asked = sum(s["asked"] for s in stages.values())
    assert all(stages[k]["asked"] > 0 for k in "012"), stages  # the expert presses all three
    expert = sum(s["expert_right"] * s["asked"] for s in stages.values())
    assert expert >= 0.7 * asked, stages
    assert all(0 <= s["policy_right"] <= 1 for s in stages.values())
    spacing = result["button_spacing_m"]
    assert 0.02 < spacing < 0.3, spacing  # the buttons' centres, not a zero or a scene-sized distance
    # the median expert action lies within one button spacing of the answer (it heads for it)
    assert all(s["expert_to_answer_m"] < spacing for s in stages.values()), (stages, spacing)
    assert result["first_press_right"] == 1 and not result["closed_loop"]  # the expert's first press is right
    # closed loop the two-step policy drives: it does not finish the task, so it is asked every 4 steps of the
    # horizon, where the expert's episode ends after its third press; no expert column
    loop = json.loads(closed.read_text())
    assert loop["closed_loop"] and 0 <= loop["first_press_right"] <= 1
    assert all(r["first_chunk_right"] in (0, 1) for r in (result, loop))
    assert sum(s["asked"] for s in loop["by_presses_done"].values()) == PushButtons.horizon // 4 > asked, loop
    assert all(s["expert_right"] is None and s["expert_to_answer_m"] is None for s in loop["by_presses_done"].values())
    # the probes read a hidden state that differs between episodes: 12 points in 128 dims are fitted exactly
    pr = json.loads(probed.read_text())["probe"]
    assert (pr["train_episodes"], pr["test_episodes"]) == (12, 3)
    assert pr["first_colour"][0] == pr["layout"][0] == pr["first_button"][0] == 1.0, pr
    assert all(0 <= a <= 1 for a in pr["first_colour"] + pr["layout"] + pr["first_button"])
    without = json.loads(forgot.read_text())  # the same episodes, the policy's memory cleared before every chunk
    assert without["forget"] and not result["forget"]
    assert [(s["asked"], s["expert_right"]) for s in without["by_presses_done"].values()] == \
        [(s["asked"], s["expert_right"]) for s in stages.values()]


def test_bad_arguments_are_refused(capsys):
    with pytest.raises(SystemExit) as e:
        _load().main(["nowhere", "--episodes", "0"])
    assert e.value.code == 2 and "--episodes and --every must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        _load().main(["nowhere", "--first-seed", "-1"])
    assert e.value.code == 2 and "--first-seed must be >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        _load().main(["nowhere", "--probe", "5"])
    assert e.value.code == 2 and "--probe N fits on N >= 10" in capsys.readouterr().err
    assert sys.modules.get("push_buttons_choices") is None
