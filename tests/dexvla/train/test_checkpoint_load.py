"""Loading a real checkpoint for inference refuses, before anything in it is loaded and in one line naming the
file: damaged files (the manifest), custom code (``auto_map``), weights that only a pickle holds, and exp.json
dims that disagree with the norm stats. The checkpoint is a real one from the real trainer (tests/checkpoints.py)."""

from __future__ import annotations

import ast
import json
import logging
import pickle
from pathlib import Path

import pytest

from dexvla.models.presets import build_llm
from dexvla.models.tokenizer import load_tokenizer
from dexvla.policies.runtime import Policy
from dexvla.serve.scripted import MeanActionPolicy
from dexvla.train.checkpoint import CheckpointError

from ...checkpoints import copy_checkpoint, edit_json, flip_last_byte
from ...source import parse_file

REPO = Path(__file__).resolve().parents[3]


def load(folder: Path, **kw) -> Policy:
    return Policy.from_checkpoint(folder, device="cpu", **kw)


def plant_custom_code(folder: Path, marker: Path, config: str = "tokenizer_config.json") -> None:
    """A Python file in ``folder`` that would create ``marker`` if imported, named by ``config``'s auto_map."""
    (folder / "evil.py").write_text(f"import pathlib\npathlib.Path({str(marker)!r}).write_text('ran')\n")

    def edit(d):
        d["auto_map"] = {"AutoTokenizer": ["evil.EvilTokenizer", None], "AutoConfig": "evil.EvilConfig"}
        d["tokenizer_class"] = "EvilTokenizer"

    edit_json(folder, config, edit)


def pickled_llm_folder(folder: Path, architecture: dict, marker: Path) -> Path:
    """An HF folder whose only weights are a pytorch_model.bin that would create ``marker`` if unpickled."""
    class Boom:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(architecture))
    (folder / "pytorch_model.bin").write_bytes(pickle.dumps({"model.embed_tokens.weight": Boom()}))
    return folder


def test_damaged_files_are_refused_at_load_and_corruption_under_verify(tiny_checkpoint, tmp_path):
    truncated = copy_checkpoint(tiny_checkpoint, tmp_path / "truncated")
    weights = truncated / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match=r"model.safetensors: \d+ bytes, manifest.json records \d+ \(truncated"):
        load(truncated)
    with pytest.raises(CheckpointError, match="truncated"):
        MeanActionPolicy.from_checkpoint(truncated)

    flipped = copy_checkpoint(tiny_checkpoint, tmp_path / "flipped")
    flip_last_byte(flipped / "model.safetensors")
    assert load(flipped).info().state_dim == 7  # the size is right: the quick check passes it
    with pytest.raises(CheckpointError, match=r"model.safetensors: sha256 [0-9a-f]+\.\.\. differs") as e:
        load(flipped, verify=True)
    assert str(flipped / "model.safetensors") in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(CheckpointError, match="sha256"):
        MeanActionPolicy.from_checkpoint(flipped, verify=True)
    assert load(tiny_checkpoint, verify=True).info().state_dim == 7


def test_a_checkpoint_saved_before_manifests_loads_with_a_warning(tiny_checkpoint, tmp_path, caplog):
    old = copy_checkpoint(tiny_checkpoint, tmp_path / "old")
    (old / "manifest.json").unlink()
    with caplog.at_level(logging.WARNING, logger="dexvla.checkpoint"):
        assert load(old).info().action_dim == 7
    assert f"{old}: no manifest.json" in caplog.text
    with pytest.raises(CheckpointError, match="manifest.json: missing, so the checkpoint cannot be verified"):
        load(old, verify=True)


@pytest.mark.parametrize("field, value, key, saved", [("state_dim", 6, "state", 7), ("action_dim", 8, "action", 7)])
def test_dims_that_disagree_with_the_norm_stats_are_refused_at_load(tiny_checkpoint, tmp_path, field, value, key,
                                                                    saved):
    folder = copy_checkpoint(tiny_checkpoint, tmp_path / "ckpt")
    edit_json(folder, "exp.json", lambda d: d["dataset"].update({field: value}))
    expected = (f"{folder / 'exp.json'}: dataset.{field} is {value}, but {folder / 'norm_stats.json'} holds {key} "
                f"statistics of {saved} dims")
    with pytest.raises(CheckpointError) as e:
        load(folder)
    assert str(e.value).startswith(expected) and "\n" not in str(e.value)
    with pytest.raises(CheckpointError, match=f"dataset.{field} is {value}"):
        MeanActionPolicy.from_checkpoint(folder)


def test_custom_code_is_refused_and_never_runs(tiny_checkpoint, tmp_path):
    marker = tmp_path / "ran"
    folder = copy_checkpoint(tiny_checkpoint, tmp_path / "ckpt")
    plant_custom_code(folder, marker)
    with pytest.raises(CheckpointError, match=r"tokenizer_config.json: names custom code \(auto_map\)"):
        load(folder)
    with pytest.raises(CheckpointError, match="names custom code"):
        load_tokenizer(folder)
    with pytest.raises(CheckpointError, match="names custom code"):
        MeanActionPolicy.from_checkpoint(folder)

    # a local HF folder the checkpoint's config names: refused even where the recorded architecture means it is
    # not read, and where it is read (no architecture recorded)
    hf = tmp_path / "hf_llm"
    hf.mkdir()
    (hf / "config.json").write_text(json.dumps({"model_type": "qwen2", "auto_map": {"AutoConfig": "evil.EvilConfig"}}))
    (hf / "evil.py").write_text((folder / "evil.py").read_text())
    named = copy_checkpoint(tiny_checkpoint, tmp_path / "named")
    edit_json(named, "config.json", lambda d: d["model"]["vlm"].update(llm=str(hf)))
    with pytest.raises(CheckpointError, match=rf"{hf / 'config.json'}: names custom code \(auto_map\)"):
        load(named)
    with pytest.raises(CheckpointError, match="names custom code"):
        build_llm(str(hf), 100)
    assert not marker.exists()


def test_a_model_folder_holding_only_pickled_weights_is_refused(tiny_checkpoint, tmp_path):
    marker = tmp_path / "unpickled"
    arch = json.loads((tiny_checkpoint / "config.json").read_text())["architecture"]["llm"]
    hf = pickled_llm_folder(tmp_path / "hf_llm", arch, marker)
    folder = copy_checkpoint(tiny_checkpoint, tmp_path / "ckpt")

    def name_the_folder(d):  # as a checkpoint recording no architecture: its LLM comes from the folder
        del d["architecture"]
        d["model"]["vlm"]["llm"] = str(hf)

    edit_json(folder, "config.json", name_the_folder)
    with pytest.raises(CheckpointError, match=rf"{hf}: no safetensors weights .*pytorch_model.bin: pickled weights"):
        load(folder)
    (hf / "config.json").write_text(json.dumps({**arch, "transformers_weights": "pytorch_model.bin"}))
    with pytest.raises(CheckpointError, match="transformers_weights names 'pytorch_model.bin', not safetensors"):
        build_llm(str(hf), 100)
    assert not marker.exists()


def _calls(attr: str):
    for path in sorted((REPO / "dexvla").rglob("*.py")) + sorted((REPO / "dostwins").rglob("*.py")):
        for node in ast.walk(parse_file(path)):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == attr:
                yield f"{path.relative_to(REPO)}:{node.lineno}", node


def _false(node: ast.Call, name: str, value: bool = False) -> bool:
    return any(k.arg == name and isinstance(k.value, ast.Constant) and k.value.value is value for k in node.keywords)


def test_every_transformers_load_refuses_remote_code():
    """Wherever transformers loads anything, it is told not to run a folder's code (a folder with custom code
    is refused before that, so this is the second line of defence), and model weights come from safetensors."""
    loads = list(_calls("from_pretrained")) + list(_calls("from_config"))
    assert len(loads) >= 7, loads
    assert [where for where, node in loads if not _false(node, "trust_remote_code")] == []
    models = [(where, node) for where, node in _calls("from_pretrained")
              if not (isinstance(node.func.value, ast.Name) and node.func.value.id in ("AutoTokenizer", "AutoConfig"))]
    assert len(models) >= 2 and [where for where, node in models if not _false(node, "use_safetensors", True)] == []
