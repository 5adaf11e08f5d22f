"""A checkpoint is written once and read in one place: config.json owns the model config (exp.json the Exp's other
sections and the dataset), :func:`read_checkpoint` is what every loader reads through, checkpoints that still hold
the model config in both files load with config.json's, and a checkpoint's file names are spelled in one module.
The checkpoint is a real one from the real trainer (tests/checkpoints.py)."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

from dexvla.checkpoint_files import CONFIG_FILE, EXP_FILE, CheckpointError
from dexvla.exp import load_exp
from dexvla.policies.checkpoint import Checkpoint, read_checkpoint
from dexvla.policies.runtime import Policy
from dexvla.serve.scripted import MeanActionPolicy

from ...checkpoints import copy_checkpoint, edit_json
from ...source import parse_file

REPO = Path(__file__).resolve().parents[3]
FILE_NAMES = ("exp.json", "config.json", "norm_stats.json", "model.safetensors", "manifest.json", "trainer_state",
              "state.json", "ema.safetensors", ".complete")
# modules that spell one of those names, and why
SPELLED = {
    "dexvla/checkpoint_files.py": "the one home of a checkpoint's file names",
    "dexvla/data/stats.py": "NORM_STATS_FILE: a dataset's norm_stats.json (a checkpoint's copy takes its name)",
    "dexvla/models/presets.py": "an HF model folder's config.json and model.safetensors (transformers' names)",
    "dexvla/data/transforms.py": "names norm_stats.json in its errors; data.stats imports it, so it cannot import "
                                 "the name from there",
    "dexvla/data/cli.py": "the demo writes a dataset's norm_stats.json (a module of the data engineer)",
}


def test_the_model_config_lives_in_config_json_only(tiny_checkpoint):
    exp_json = json.loads((tiny_checkpoint / EXP_FILE).read_text())
    model_json = json.loads((tiny_checkpoint / CONFIG_FILE).read_text())
    assert set(model_json) == {"policy", "model", "architecture"} and model_json["policy"] == "oft"
    assert set(exp_json) == {"exp", "exp_overrides", "config", "dataset"}
    assert "model" not in exp_json["config"] and exp_json["exp"] == "dexvla.exp.policies:OFTExp"

    ck = read_checkpoint(tiny_checkpoint)
    assert isinstance(ck, Checkpoint) and ck.policy == "oft" and ck.model == model_json["model"]
    assert ck.model["horizon"] == 4 and ck.architecture == model_json["architecture"]
    assert set(ck.sections) == {"trainer", "optimizer", "data", "action", "augment", "tokenizer", "inference"}
    assert ck.dataset.state_dim == 7 and ck.dataset.gripper_dims == [6] and ck.stats.horizon == 4
    assert ck.exp_config()["model"] is ck.model and ck.ema_path is None

    exp, again = load_exp(ck)  # what load_exp and the runtime build agree with what was read
    assert again is ck and exp.model.horizon == 4 and exp.trainer.max_steps == 1
    policy = Policy.from_checkpoint(tiny_checkpoint, device="cpu")
    assert policy.horizon == 4 and policy.info().model == "dexvla.exp.policies:OFTExp"
    assert MeanActionPolicy.from_checkpoint(tiny_checkpoint).info() == ck.policy_info(
        policy="mean_action", model="mean action of checkpoint-00000001")


def test_a_checkpoint_with_the_model_config_in_both_files_loads_config_jsons(tiny_checkpoint, tmp_path):
    """As checkpoints were saved before config.json owned the model config: exp.json held it too (and the policy).
    Its copy is not read, even where it disagrees."""
    old = copy_checkpoint(tiny_checkpoint, tmp_path / "old")
    model = json.loads((old / CONFIG_FILE).read_text())["model"]

    def both(d: dict) -> None:
        d["policy"] = "oft"
        d["config"]["model"] = {**model, "horizon": 99}

    edit_json(old, EXP_FILE, both)
    ck = read_checkpoint(old)
    assert ck.model["horizon"] == 4 and "model" not in ck.sections
    exp, _ = load_exp(old)
    assert exp.model.horizon == 4
    assert Policy.from_checkpoint(old, device="cpu").horizon == 4
    assert MeanActionPolicy.from_checkpoint(old).info().horizon == 4


@pytest.mark.parametrize("name, edit, message", [
    (CONFIG_FILE, lambda d: d.pop("model"), "config.json: lacks the 'model' field"),
    (CONFIG_FILE, lambda d: d.update(policy=""), "config.json: policy is empty"),
    (CONFIG_FILE, lambda d: d.update(policy="nope"), "config.json: unknown policy 'nope'"),
    (EXP_FILE, lambda d: d.update(config=[]), "exp.json: config must be an object, got list"),
    (EXP_FILE, lambda d: d["dataset"].update(state_dim="seven"), "exp.json: dataset.state_dim: expected an integer"),
    (EXP_FILE, lambda d: d.update(exp_overrides="all"), "exp.json: exp_overrides must be a list"),
])
def test_what_the_files_must_hold_is_checked_in_one_line_naming_the_file(tiny_checkpoint, tmp_path, name, edit,
                                                                          message):
    folder = copy_checkpoint(tiny_checkpoint, tmp_path / "ckpt")
    edit_json(folder, name, edit)
    with pytest.raises(CheckpointError) as e:
        Policy.from_checkpoint(folder, device="cpu")
    assert message in str(e.value) and str(folder / name) in str(e.value) and "\n" not in str(e.value)


def test_a_checkpoints_file_names_are_spelled_in_one_module():
    """No module spells a checkpoint file's name but checkpoint_files (and the few that name another folder's file
    of the same name): the others take the constants."""
    spelled = {}
    for path in sorted((REPO / "dexvla").rglob("*.py")):
        for node in ast.walk(parse_file(path)):
            if isinstance(node, ast.Constant) and node.value in FILE_NAMES:
                spelled.setdefault(path.relative_to(REPO).as_posix(), []).append(f"{node.lineno}: {node.value}")
    assert {p: lines for p, lines in spelled.items() if p not in SPELLED} == {}
    assert "dexvla/checkpoint_files.py" in spelled
