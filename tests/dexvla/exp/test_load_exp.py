"""exp.json -> the same Exp: its own class when importable; the policy's registered Exp only when nothing of the
class would be lost; a refusal that says how to fix it otherwise."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from typing import Any

import pytest

from dexvla.exp import CogACTExp, TrainerConfig
from dexvla.exp.base import EXP_FILE, exp_overrides, load_exp


@dataclass
class ConfigOnlyExp(CogACTExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(max_steps=7))


@dataclass
class OverridingExp(CogACTExp):
    def callbacks(self) -> list[Any]:
        return ["mine"]

    @property
    def output_dir_name(self) -> str:
        return "x"

    def build_processor(self, tokenizer: Any, policy: Any, image_keys: list[str]) -> Any:
        return super().build_processor(tokenizer, policy, image_keys)


@dataclass
class TrainingOnlyExp(CogACTExp):
    def callbacks(self) -> list[Any]:
        return ["mine"]


def saved(tmp_path, instance, **edit) -> str:
    data = {**instance.to_json(), **edit}
    (tmp_path / EXP_FILE).write_text(json.dumps(data))
    return str(tmp_path)


def test_overrides_are_recorded():
    assert exp_overrides(ConfigOnlyExp) == [] and exp_overrides(CogACTExp) == []
    assert exp_overrides(OverridingExp) == ["build_processor", "callbacks", "output_dir_name"]
    assert OverridingExp().to_json()["exp_overrides"] == ["build_processor", "callbacks", "output_dir_name"]


def test_an_importable_class_is_rebuilt_as_itself(tmp_path):
    exp, _ = load_exp(saved(tmp_path, OverridingExp()))
    assert type(exp) is OverridingExp and exp.callbacks() == ["mine"]


def test_a_config_only_script_class_falls_back_exactly(tmp_path, caplog):
    folder = saved(tmp_path, ConfigOnlyExp(), exp="__main__:GoneExp")
    with caplog.at_level(logging.WARNING):
        exp, _ = load_exp(folder)
    assert type(exp) is CogACTExp and exp.trainer.max_steps == 7 and not caplog.records


def test_a_script_class_with_overrides_is_refused(tmp_path):
    folder = saved(tmp_path, OverridingExp(), exp="__main__:GoneExp")
    with pytest.raises(ValueError, match=r"__main__:GoneExp overrides build_processor, which cannot be loaded here"
                                         r".*ran as a script.*importable module"):
        load_exp(folder)


def test_overrides_serving_does_not_call_are_not_needed(tmp_path):
    exp, _ = load_exp(saved(tmp_path, TrainingOnlyExp(), exp="__main__:GoneExp"))
    assert type(exp) is CogACTExp


def test_an_untrusted_checkpoint_imports_nothing_it_names(tmp_path, monkeypatch):
    """With import_modules off, a module the checkpoint names is never imported (its code would run)."""
    (tmp_path / "planted_exp_module.py").write_text(
        "import pathlib\npathlib.Path(__file__).with_name('RAN').write_text('x')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    folder = tmp_path / "ckpt"
    folder.mkdir()
    exp, _ = load_exp(saved(folder, ConfigOnlyExp(), exp="planted_exp_module:X"), import_modules=False)
    assert type(exp) is CogACTExp and not (tmp_path / "RAN").exists()
    load_exp(folder)  # trusted: imported (the module runs)
    assert (tmp_path / "RAN").exists()


def test_a_checkpoint_from_before_the_record_warns(tmp_path, caplog):
    data = OverridingExp().to_json()
    data.pop("exp_overrides")
    (tmp_path / EXP_FILE).write_text(json.dumps({**data, "exp": "nowhere.at_all:GoneExp"}))
    with caplog.at_level(logging.WARNING, logger="dexvla.exp"):
        exp, _ = load_exp(tmp_path)
    assert type(exp) is CogACTExp
    assert "nowhere.at_all:GoneExp is not importable here" in caplog.text
