"""A checkpoint -> the same Exp: its own class when loadable; the policy's registered Exp only when nothing of the
class would be lost; a refusal that says how to fix it otherwise (the same for serving: Policy.from_checkpoint).
The checkpoint is a real one from the real trainer (tests/checkpoints.py) whose exp.json records the Exp here."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from dexvla.checkpoint_files import CheckpointError
from dexvla.exp import OFTExp, TrainerConfig, load_exp
from dexvla.exp.base import exp_overrides
from dexvla.policies.runtime import Policy
from dexvla.policies.types import DatasetInfo

from ...checkpoints import copy_checkpoint, edit_json


@dataclass
class ConfigOnlyExp(OFTExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(max_steps=7))


@dataclass
class OverridingExp(OFTExp):
    def callbacks(self) -> list[Any]:
        return ["mine"]

    @property
    def output_dir_name(self) -> str:
        return "x"

    def build_processor(self, tokenizer: Any, policy: Any, image_keys: list[str]) -> Any:
        return super().build_processor(tokenizer, policy, image_keys)


@dataclass
class TrainingOnlyExp(OFTExp):
    def callbacks(self) -> list[Any]:
        return ["mine"]


def saved(tiny_checkpoint: Path, tmp_path: Path, instance: OFTExp, **edit: Any) -> Path:
    """A copy of the tiny checkpoint whose exp.json is what training ``instance`` writes (then ``edit``)."""
    folder = copy_checkpoint(tiny_checkpoint, tmp_path / "ckpt")

    def record(d: dict) -> None:
        exp_json, _ = instance.checkpoint_json(DatasetInfo(**d["dataset"]), None)
        d.clear()
        d.update({**exp_json, **edit})

    edit_json(folder, "exp.json", record)
    return folder


def test_overrides_are_recorded():
    assert exp_overrides(ConfigOnlyExp) == [] and exp_overrides(OFTExp) == []
    assert exp_overrides(OverridingExp) == ["build_processor", "callbacks", "output_dir_name"]
    exp_json, _ = OverridingExp().checkpoint_json(DatasetInfo.empty(), None)
    assert exp_json["exp_overrides"] == ["build_processor", "callbacks", "output_dir_name"]


def test_an_importable_class_is_rebuilt_as_itself(tiny_checkpoint, tmp_path):
    exp, _ = load_exp(saved(tiny_checkpoint, tmp_path, OverridingExp()))
    assert type(exp) is OverridingExp and exp.callbacks() == ["mine"]


def test_a_config_only_script_class_falls_back_exactly(tiny_checkpoint, tmp_path, caplog):
    folder = saved(tiny_checkpoint, tmp_path, ConfigOnlyExp(), exp="__main__:GoneExp")
    with caplog.at_level(logging.WARNING):
        exp, _ = load_exp(folder)
    assert type(exp) is OFTExp and exp.trainer.max_steps == 7 and not caplog.records


def test_a_script_class_with_overrides_is_refused(tiny_checkpoint, tmp_path):
    folder = saved(tiny_checkpoint, tmp_path, OverridingExp(), exp="__main__:GoneExp")
    message = (r"exp.json: its Exp __main__:GoneExp overrides build_processor, which cannot be loaded here"
               r".*ran as a script.*importable module")
    with pytest.raises(CheckpointError, match=message):
        load_exp(folder)
    with pytest.raises(CheckpointError, match=message):  # serving it would lose the override just the same
        Policy.from_checkpoint(folder, device="cpu")


def test_overrides_serving_does_not_call_are_not_needed(tiny_checkpoint, tmp_path):
    folder = saved(tiny_checkpoint, tmp_path, TrainingOnlyExp(), exp="__main__:GoneExp")
    exp, _ = load_exp(folder)
    assert type(exp) is OFTExp
    assert Policy.from_checkpoint(folder, device="cpu").info().model == "__main__:GoneExp"


def test_an_untrusted_checkpoint_imports_nothing_it_names(tiny_checkpoint, tmp_path, monkeypatch):
    """With import_modules off (and under verify), a module the checkpoint names is never imported (its code
    would run)."""
    (tmp_path / "planted_exp_module.py").write_text(
        "import pathlib\npathlib.Path(__file__).with_name('RAN').write_text('x')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    folder = saved(tiny_checkpoint, tmp_path, ConfigOnlyExp(), exp="planted_exp_module:X")
    exp, _ = load_exp(folder, import_modules=False)
    assert type(exp) is OFTExp and not (tmp_path / "RAN").exists()
    Policy.from_checkpoint(folder, device="cpu", verify=True)
    assert not (tmp_path / "RAN").exists()
    load_exp(folder)  # trusted: imported (the module runs)
    assert (tmp_path / "RAN").exists()


def test_a_checkpoint_from_before_the_record_warns(tiny_checkpoint, tmp_path, caplog):
    folder = saved(tiny_checkpoint, tmp_path, OverridingExp(), exp="nowhere.at_all:GoneExp")
    edit_json(folder, "exp.json", lambda d: d.pop("exp_overrides"))
    with caplog.at_level(logging.WARNING, logger="dexvla.checkpoint"):
        exp, _ = load_exp(folder)
    assert type(exp) is OFTExp
    assert "nowhere.at_all:GoneExp is not importable here" in caplog.text
