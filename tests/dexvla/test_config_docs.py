"""Every field of every config dataclass has its line in its class's ``Args:`` block (or a base class's): what it
is, its units and allowed values. ``--print-config`` and an Exp script's ``--help`` show each field with its value
and that line."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import pytest

import dexvla.exp  # (loads every config class: the sections, the policies', the Exps)
from dexvla.exp import CogACTExp
from dexvla.fields import Config, describe, field_docs, format_fields
from dexvla.serve.protocol import Limits
from dexvla.serve.scripted import ScriptedSpec
from dexvla.serve.server import ServeConfig

OTHER_CONFIGS = (ServeConfig, Limits, ScriptedSpec)  # configs of the command lines that are not Exp sections


def config_classes() -> list[type]:
    found, todo = [], list(Config.__subclasses__())
    while todo:
        cls = todo.pop()
        if cls.__module__.startswith("dexvla.") and dataclasses.is_dataclass(cls):
            found.append(cls)
        todo += cls.__subclasses__()
    return sorted(found, key=lambda c: c.__qualname__) + list(OTHER_CONFIGS)


def undocumented(cls: type) -> list[str]:
    docs = field_docs(cls)
    return [f"{cls.__module__}.{cls.__qualname__}.{f.name}" for f in dataclasses.fields(cls) if f.name not in docs]


def test_every_field_of_every_config_class_has_its_line():
    classes = config_classes()
    names = {c.__name__ for c in classes}
    assert {"TrainerConfig", "OptimizerConfig", "DataConfig", "ActionConfig", "TokenizerConfig", "InferenceConfig",
            "PolicyConfig", "VLMConfig", "CogACTConfig", "OFTConfig", "Pi0Config", "MemVLAConfig", "DiscreteConfig",
            "BaseExp", "ServeConfig"} <= names
    assert [name for cls in classes for name in undocumented(cls)] == []


def test_a_field_added_without_its_line_is_found():
    @dataclass
    class Grown(dexvla.exp.OFTConfig):
        """A config that gained a field.

        Args:
            documented: has its line.
        """

        documented: int = 0
        forgotten: int = 1

    assert undocumented(Grown) == [f"{__name__}.test_a_field_added_without_its_line_is_found.<locals>.Grown.forgotten"]
    assert field_docs(Grown)["horizon"].startswith("actions per predicted chunk")  # inherited from PolicyConfig



def test_print_config_shows_each_field_with_its_value_and_line(capsys):
    assert CogACTExp.main(["--print-config", "--set", "optimizer.lr=0.5", "--set", "model.dit_size=tiny"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("# dexvla.exp.policies:CogACTExp (policy cogact)")
    by_path = {line.split(" = ")[0]: line for line in lines[1:]}
    assert by_path.keys() == {path for path, _, _ in describe(CogACTExp())}
    assert "optimizer.lr = 0.5" in by_path["optimizer.lr"] and "# peak learning rate" in by_path["optimizer.lr"]
    assert by_path["model.dit_size"].startswith('model.dit_size = "tiny"')
    assert "tiny (64 wide" in by_path["model.dit_size"]
    assert by_path["model.vlm.image_size"].split("#")[1].strip().startswith("pixels per side")
    assert all("  # " in line for line in lines[1:])  # every field explained


def test_help_lists_the_fields_with_their_defaults(capsys):
    with pytest.raises(SystemExit) as e:
        CogACTExp.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "CogACTExp: CogACT: cognition token -> DiT diffusion head" in out
    assert "CogACTExp(trainer:" not in out  # not the dataclass's generated signature
    assert format_fields(CogACTExp()) in out
    assert "trainer.max_steps = 10000" in out and "# optimizer steps to train for" in out
