"""dexvla.train.checkpoint: save, reload and resume bit-identically; atomic folders; clear errors."""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
import random
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from torch import nn

from dexvla import checkpoint_files
from dexvla.models import weights
from dexvla.train import checkpoint as ck
from dexvla.train.checkpoint import (
    CHECKPOINT_PREFIX,
    CheckpointError,
    MissingCheckpointFile,
    check_manifest,
    latest_checkpoint,
    list_checkpoints,
    load_model_weights,
    load_trainer_state,
    read_json_file,
    refuse_custom_code,
    save_checkpoint,
    write_manifest,
)

MODEL_CONFIG = {"name": "tiny", "dims": [4, 4, 2]}
EXP_CONFIG = {"seed": 0, "lr": 0.01, "data": {"path": "/data/x"}}


# ----------------------------------------------------------------------------------------------------------
# a tiny training set-up: tied weights, dropout, two param groups, warmup + cosine schedule


def make_model(seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    first, tied = nn.Linear(4, 4), nn.Linear(4, 4)
    tied.weight = first.weight
    model = nn.Sequential(first, nn.Tanh(), nn.Dropout(0.25), tied, nn.Tanh(), nn.Linear(4, 2))
    model.register_parameter("unused", nn.Parameter(torch.zeros(3)))  # never gets a grad: no optimizer state
    model.register_buffer("scale", torch.tensor([1.5, 2.0], dtype=torch.bfloat16))
    return model


def warmup_cosine(step: int) -> float:
    if step < 2:
        return (step + 1) / 2
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - 2) / 10)))


def make_training(seed: int):
    model = make_model(seed)
    groups = [
        {"params": [model[0].weight, model[0].bias, model[3].bias]},
        {"params": [model[5].weight, model[5].bias, model.unused], "lr": 5e-3, "weight_decay": 0.0,
         "betas": (0.8, 0.95)},
    ]
    opt = torch.optim.AdamW(groups, lr=1e-2, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine)
    return model, opt, sched, np.random.default_rng(seed)


def train(model, opt, sched, gen, n: int) -> list[float]:
    """Each step draws from every RNG a checkpoint restores: a Generator, numpy's and python's global
    ones and torch's (dropout)."""
    losses = []
    model.train()
    for _ in range(n):
        x = torch.from_numpy(gen.standard_normal((8, 4)).astype(np.float32))
        target = torch.full((8, 2), float(np.random.rand()) * random.random())
        loss = ((model(x) * model.scale.float() - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    return losses


def seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def save(out: Path, step: int, model, opt, sched, gen, **kw) -> Path:
    return save_checkpoint(out, step, model=model, model_config=MODEL_CONFIG, exp_config=EXP_CONFIG,
                           optimizer=opt, scheduler=sched, generators=[gen], **kw)


def assert_same(a, b, where: str = "") -> None:
    """Equal structure, types and values; tensors equal in dtype, shape and bits."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, f"{where}: {a!r} vs {b!r}"


def weights_only(out: Path, step: int, model: nn.Module | None = None, **kw) -> Path:
    return save_checkpoint(out, step, model=model or nn.Linear(2, 2), model_config=MODEL_CONFIG,
                           exp_config=EXP_CONFIG, trainer_state=False, **kw)


# ----------------------------------------------------------------------------------------------------------
# round trip and resume


def test_reload_restores_model_optimizer_scheduler_and_rngs(tmp_path):
    seed_all(0)
    model, opt, sched, gen = make_training(0)
    train(model, opt, sched, gen, 3)
    folder = save(tmp_path, 3, model, opt, sched, gen,
                  state={"epoch": 1, "samples_seen": 24, "extra": {"best": 0.5}})
    assert folder == tmp_path / f"{CHECKPOINT_PREFIX}00000003"
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    opt_state = copy.deepcopy(opt.state_dict())
    last_lr = sched.get_last_lr()
    draws = (torch.rand(3), random.random(), np.random.rand(), gen.random())
    sched.step()
    next_lr = sched.get_last_lr()

    seed_all(123)
    model2, opt2, sched2, gen2 = make_training(7)
    load_model_weights(folder, model2)
    state = load_trainer_state(folder, opt2, sched2, [gen2])

    assert_same({k: v for k, v in model2.state_dict().items()}, weights, "model")
    assert model2[0].weight is model2[3].weight
    assert model2[0].weight.data_ptr() == model2[3].weight.data_ptr()
    assert len(opt_state["state"]) == 5  # the unused parameter has no state
    assert_same(opt2.state_dict(), opt_state, "optimizer")
    assert sched2.get_last_lr() == last_lr
    assert torch.equal(torch.rand(3), draws[0])
    assert (random.random(), np.random.rand(), gen2.random()) == draws[1:]
    sched2.step()
    assert sched2.get_last_lr() == next_lr
    assert state == {"step": 3, "epoch": 1, "samples_seen": 24, "extra": {"best": 0.5}}


def test_resumed_training_is_bit_identical(tmp_path):
    seed_all(0)
    model, opt, sched, gen = make_training(0)
    reference = train(model, opt, sched, gen, 6)
    final = {k: v.clone() for k, v in model.state_dict().items()}

    seed_all(0)
    model, opt, sched, gen = make_training(0)
    assert train(model, opt, sched, gen, 3) == reference[:3]
    folder = save(tmp_path, 3, model, opt, sched, gen)
    del model, opt, sched, gen

    seed_all(5)
    model, opt, sched, gen = make_training(1)
    load_model_weights(folder, model)
    assert load_trainer_state(folder, opt, sched, [gen])["step"] == 3
    assert train(model, opt, sched, gen, 3) == reference[3:]
    assert_same(dict(model.state_dict()), final, "weights after 6 steps")


def test_layout_tied_weights_stored_once_and_dtypes_kept(tmp_path):
    model = make_model(0)
    ema = dict(model.state_dict())  # views of the live tensors: the tie is visible here too
    folder = save_checkpoint(tmp_path, 0, model=model, model_config=MODEL_CONFIG, exp_config=EXP_CONFIG,
                             ema_state=ema, state={"extra": [1, 2]})
    names = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    assert names == [".complete", "config.json", "exp.json", "manifest.json", "model.safetensors",
                     "trainer_state/ema.safetensors", "trainer_state/rng.json", "trainer_state/rng.safetensors",
                     "trainer_state/state.json"]
    with safe_open(str(folder / "model.safetensors"), framework="pt") as f:
        assert "0.weight" in f.keys() and "3.weight" not in f.keys()
        assert json.loads(f.metadata()["dexvla.aliases"]) == {"3.weight": "0.weight"}
        assert f.get_tensor("scale").dtype == torch.bfloat16
    assert read_json_file(folder, "config.json") == MODEL_CONFIG
    assert read_json_file(folder, "exp.json") == EXP_CONFIG
    state = load_trainer_state(folder)
    assert state["extra"] == [1, 2] and state["epoch"] == 0 and state["samples_seen"] == 0
    assert state["ema"]["3.weight"] is state["ema"]["0.weight"]
    assert_same(state["ema"], {k: v.detach().clone() for k, v in ema.items()}, "ema")


def test_views_sharing_memory_and_non_contiguous_tensors(tmp_path):
    base = torch.arange(12, dtype=torch.int64)
    tensors = {"whole": base.view(3, 4), "half": base[6:], "t": base.view(3, 4).t(), "again": base.view(3, 4),
               "empty": torch.zeros(0, 2), "half16": torch.ones(3, dtype=torch.float16)}
    folder = weights_only(tmp_path, 1, model=tensors)
    with safe_open(str(folder / "model.safetensors"), framework="pt") as f:
        assert sorted(f.keys()) == ["empty", "half", "half16", "t", "whole"]
        for k in f.keys():
            assert_same(f.get_tensor(k), tensors[k].contiguous(), k)


def test_scheduler_keeps_only_json_parts_of_lr_lambdas(tmp_path):
    class Warmup:
        def __init__(self, n: int):
            self.n = n
            self.shape = math.sqrt  # not JSON: dropped, the fresh object's own stays

        def __call__(self, step: int) -> float:
            return min(1.0, (step + 1) / self.n)

    model = nn.Linear(2, 2)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, Warmup(4))
    for _ in range(2):
        opt.step()
        sched.step()
    folder = save_checkpoint(tmp_path, 2, model=model, model_config={}, exp_config={}, optimizer=opt, scheduler=sched)
    doc = read_json_file(folder / "trainer_state", "scheduler.json")
    assert doc["dropped"] == ["lr_lambdas.0.shape"]

    opt2 = torch.optim.SGD(nn.Linear(2, 2).parameters(), lr=0.1)
    sched2 = torch.optim.lr_scheduler.LambdaLR(opt2, Warmup(9))
    load_trainer_state(folder, opt2, sched2, restore_rng=False)
    assert sched2.lr_lambdas[0].n == 4 and sched2.lr_lambdas[0].shape is math.sqrt
    assert sched2.last_epoch == 2 and sched2.get_last_lr() == sched.get_last_lr()
    sched.step()
    sched2.step()
    assert sched2.get_last_lr() == sched.get_last_lr()


# ----------------------------------------------------------------------------------------------------------
# folders: limits, replacement, completeness


def test_save_total_limit_keeps_newest_and_never_the_one_just_written(tmp_path):
    for step in range(1, 6):
        weights_only(tmp_path, step, save_total_limit=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["checkpoint-00000004", "checkpoint-00000005"]
    weights_only(tmp_path, 2, save_total_limit=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["checkpoint-00000002", "checkpoint-00000005"]
    for step in (6, 7):
        weights_only(tmp_path, step, save_total_limit=0)
    assert len(list_checkpoints(tmp_path)) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == [p.name for p in list_checkpoints(tmp_path)]
    with pytest.raises(ValueError, match="save_total_limit"):
        weights_only(tmp_path, 8, save_total_limit=-1)


def test_same_step_is_replaced_only_by_a_complete_save(tmp_path):
    class Broken:
        def save_pretrained(self, folder: str) -> None:
            (Path(folder) / "tokenizer.json").write_text("{}")
            raise RuntimeError("disk full")

    first = nn.Linear(2, 2)
    weights_only(tmp_path, 3, model=first)
    with pytest.raises(RuntimeError, match="disk full"):
        weights_only(tmp_path, 3, model=nn.Linear(2, 2), tokenizer=Broken())
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint-00000003"]
    second = nn.Linear(2, 2)
    folder = weights_only(tmp_path, 3, model=second)
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint-00000003"]
    fresh = nn.Linear(2, 2)
    load_model_weights(folder, fresh)
    assert torch.equal(fresh.weight, second.weight) and not torch.equal(fresh.weight, first.weight)


def test_latest_checkpoint_skips_tmp_and_incomplete_folders(tmp_path):
    assert latest_checkpoint(tmp_path) is None and latest_checkpoint(tmp_path / "nothing") is None
    weights_only(tmp_path, 1)
    two = weights_only(tmp_path, 2)
    leftover = tmp_path / ".checkpoint-00000009.tmp-1-abcdef12"
    shutil.copytree(two, leftover)  # a whole folder, marker included, but still under its temporary name
    no_marker = tmp_path / "checkpoint-00000007"
    shutil.copytree(two, no_marker)
    (no_marker / ".complete").unlink()
    marker_only = tmp_path / "checkpoint-00000008"
    marker_only.mkdir()
    (marker_only / ".complete").write_text("{}")
    assert latest_checkpoint(tmp_path) == two
    assert [p.name for p in list_checkpoints(tmp_path)] == ["checkpoint-00000001", "checkpoint-00000002"]
    with pytest.raises(ValueError, match="incomplete checkpoint"):
        load_trainer_state(marker_only)

    weights_only(tmp_path, 3)  # the next save cleans temporary folders, and nothing else
    assert not leftover.exists() and no_marker.exists() and marker_only.exists()
    assert latest_checkpoint(tmp_path).name == "checkpoint-00000003"


# ----------------------------------------------------------------------------------------------------------
# tokenizer and norm stats


def test_tokenizer_round_trip(tmp_path):
    from transformers import AutoTokenizer

    from dexvla.models.tokenizer import train_tiny_tokenizer

    tok = train_tiny_tokenizer(["pick up the cube"], vocab_size=300)
    folder = weights_only(tmp_path, 1, tokenizer=tok)
    loaded = AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    for text in ["pick up the cube", "put the red block in the bowl", "zebra?"]:
        assert loaded(text)["input_ids"] == tok(text)["input_ids"]
    assert loaded.pad_token == tok.pad_token
    assert read_json_file(folder, "config.json") == MODEL_CONFIG  # the tokenizer did not overwrite ours


def test_norm_stats_from_dict_and_from_path(tmp_path):
    stats = {"norm_stats": {"state": {"mean": [0.0, 1.0]}}, "method": "zscore", "horizon": 4}
    folder = weights_only(tmp_path / "a", 1, norm_stats=stats)
    assert read_json_file(folder, "norm_stats.json") == stats

    src = tmp_path / "stats.json"
    src.write_text(json.dumps(stats, indent=3))
    folder = weights_only(tmp_path / "b", 1, norm_stats=src)
    assert (folder / "norm_stats.json").read_bytes() == src.read_bytes()
    folder = weights_only(tmp_path / "b", 2, norm_stats=str(src))
    assert read_json_file(folder, "norm_stats.json") == stats

    with pytest.raises(FileNotFoundError, match="missing.json"):
        weights_only(tmp_path / "c", 1, norm_stats=tmp_path / "missing.json")
    src.write_text("[1, 2")
    with pytest.raises(ValueError, match="stats.json: invalid JSON"):
        weights_only(tmp_path / "c", 1, norm_stats=src)
    assert list_checkpoints(tmp_path / "c") == [] and list((tmp_path / "c").iterdir()) == []


# ----------------------------------------------------------------------------------------------------------
# the manifest


def test_manifest_lists_every_file_with_its_size_and_sha256(tmp_path):
    from dexvla.models.tokenizer import train_tiny_tokenizer

    seed_all(0)
    model, opt, sched, gen = make_training(0)
    train(model, opt, sched, gen, 1)
    folder = save(tmp_path, 1, model, opt, sched, gen, tokenizer=train_tiny_tokenizer(["pick"], vocab_size=300),
                  norm_stats={"norm_stats": {}}, ema_state=dict(model.state_dict()))
    doc = json.loads((folder / "manifest.json").read_text())
    on_disk = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    assert sorted(doc["files"]) == [n for n in on_disk if n not in ("manifest.json", ".complete")]
    assert {"model.safetensors", "tokenizer.json", "trainer_state/optimizer.safetensors",
            "trainer_state/ema.safetensors"} <= set(doc["files"])
    for name, entry in doc["files"].items():
        data = (folder / name).read_bytes()
        assert entry == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}, name
    assert check_manifest(folder, verify=True)
    (folder / "twin_eval").mkdir()  # what is added to a checkpoint later is not checked
    (folder / "twin_eval" / "episodes.jsonl").write_text("{}\n")
    assert check_manifest(folder, verify=True)


def test_manifest_refuses_missing_truncated_grown_and_corrupted_files(tmp_path):
    seed_all(0)
    model, opt, sched, gen = make_training(0)
    folder = save(tmp_path, 1, model, opt, sched, gen)
    weights = folder / "model.safetensors"
    original = weights.read_bytes()

    weights.write_bytes(original[:-8])
    truncated = r"model.safetensors: \d+ bytes, manifest.json records \d+ \(truncated"
    with pytest.raises(CheckpointError, match=truncated) as e:
        check_manifest(folder)
    assert str(weights) in str(e.value) and "\n" not in str(e.value)
    weights.write_bytes(original + b"x")
    with pytest.raises(CheckpointError, match="larger than saved"):
        check_manifest(folder)

    corrupted = bytearray(original)
    corrupted[-1] ^= 1
    weights.write_bytes(bytes(corrupted))
    assert check_manifest(folder)  # same size: only the sha256 tells
    with pytest.raises(CheckpointError, match=r"model.safetensors: sha256 [0-9a-f]{16}\.\.\. differs") as e:
        check_manifest(folder, verify=True)
    assert "\n" not in str(e.value)
    weights.write_bytes(original)

    (folder / "trainer_state" / "optimizer.safetensors").unlink()  # trainer_state/ is part of the checkpoint
    with pytest.raises(MissingCheckpointFile, match="optimizer.safetensors: missing"):
        check_manifest(folder)
    assert isinstance(MissingCheckpointFile("x"), FileNotFoundError)
    write_manifest(folder)  # a deliberate change, sealed again
    assert check_manifest(folder, verify=True)

    (folder / "norm_stats.json").write_text("{}")  # one of the checkpoint's own files, added afterwards
    with pytest.raises(CheckpointError, match="norm_stats.json: not in manifest.json"):
        check_manifest(folder)
    (folder / "norm_stats.json").unlink()
    (folder / "manifest.json").write_text('{"format": 1, "files": {"../x": {"size": 1, "sha256": "0"}}}')
    with pytest.raises(CheckpointError, match="not a path inside the checkpoint"):
        check_manifest(folder)


def test_a_checkpoint_without_a_manifest_warns_and_fails_verification(tmp_path, caplog):
    folder = weights_only(tmp_path, 1)
    (folder / "manifest.json").unlink()  # as checkpoints were saved before manifests
    with caplog.at_level(logging.WARNING, logger="dexvla.checkpoint"):
        assert check_manifest(folder) is False
    assert "no manifest.json" in caplog.text and str(folder) in caplog.text
    with pytest.raises(CheckpointError, match="manifest.json: missing, so the checkpoint cannot be verified"):
        check_manifest(folder, verify=True)


def test_custom_code_is_found_at_any_depth_of_a_config_file(tmp_path):
    (tmp_path / "tokenizer.json").write_text(json.dumps({"model": {"vocab": {"auto_map": 7}}}))  # a token, not code
    (tmp_path / "config.json").write_text(json.dumps({"architecture": {"llm": {"hidden_size": 4}}}))
    refuse_custom_code(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"architecture": {"llm": {"auto_map": {"AutoModel": "m.M"}}}}))
    with pytest.raises(CheckpointError, match=r"config.json: names custom code \(architecture.llm.auto_map\)"):
        refuse_custom_code(tmp_path)


# ----------------------------------------------------------------------------------------------------------
# errors


def test_corrupted_model_file_names_the_file(tmp_path):
    model = nn.Linear(2, 2)
    folder = weights_only(tmp_path, 1, model=model)
    path = folder / "model.safetensors"
    data = path.read_bytes()
    for broken in (data[:-4], b"not a safetensors file", b""):
        path.write_bytes(broken)
        with pytest.raises(ValueError, match="model.safetensors: not a readable safetensors file") as e:
            load_model_weights(folder, model)
        assert "\n" not in str(e.value) and str(path) in str(e.value)
    path.unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors: missing"):
        load_model_weights(folder, model)


def test_model_mismatch_lists_keys_and_shapes(tmp_path):
    folder = weights_only(tmp_path, 1, model=nn.Sequential(nn.Linear(2, 3), nn.Linear(3, 1)))
    with pytest.raises(ValueError) as e:
        load_model_weights(folder, nn.Sequential(nn.Linear(2, 4)))
    msg = str(e.value)
    assert "model.safetensors" in msg and "\n" not in msg
    assert "unexpected keys: 1.bias, 1.weight" in msg
    assert "shape mismatches: 0.weight (3, 2) vs model (4, 2)" in msg
    with pytest.raises(ValueError, match="missing keys: 2.weight, 2.bias"):
        load_model_weights(folder, nn.Sequential(nn.Linear(2, 3), nn.Linear(3, 1), nn.Linear(1, 1)))
    part = nn.Sequential(nn.Linear(2, 3))
    load_model_weights(folder, part, strict=False)  # leaves out 1.*; shapes of the rest fit
    with safe_open(str(folder / "model.safetensors"), framework="pt") as f:
        assert torch.equal(part[0].weight, f.get_tensor("0.weight"))


def test_read_json_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.json: missing"):
        read_json_file(tmp_path, "nope.json")
    (tmp_path / "bad.json").write_text("{oops")
    with pytest.raises(ValueError, match="bad.json: invalid JSON"):
        read_json_file(tmp_path, "bad.json")
    (tmp_path / "list.json").write_text("[1]")
    with pytest.raises(ValueError, match="list.json: expected a JSON object, found list"):
        read_json_file(tmp_path, "list.json")


def test_trainer_state_errors(tmp_path):
    seed_all(0)
    model, opt, sched, gen = make_training(0)
    train(model, opt, sched, gen, 1)
    with pytest.raises(ValueError, match="exp.json: exp_config is not JSON-serialisable"):
        save_checkpoint(tmp_path, 1, model=model, model_config={}, exp_config={"path": Path("/x")})
    with pytest.raises(ValueError, match="state.json: state key 'ema' is reserved"):
        save(tmp_path, 1, model, opt, sched, gen, state={"ema": 1})
    assert list(tmp_path.iterdir()) == []

    folder = save(tmp_path, 1, model, opt, sched, gen)
    before = copy.deepcopy(opt.state_dict())
    with pytest.raises(ValueError, match=r"rng.json: holds 1 numpy Generator state\(s\), 2 generator\(s\) given"):
        load_trainer_state(folder, opt, sched, [gen, gen])
    with pytest.raises(ValueError, match="optimizer.json: holds the state of a 'AdamW', not of a 'SGD'"):
        load_trainer_state(folder, torch.optim.SGD(model.parameters(), lr=0.1))
    _, opt3, _, _ = make_training(0)
    opt3.add_param_group({"params": [nn.Parameter(torch.zeros(1))]})
    with pytest.raises(ValueError, match="optimizer.json: does not fit the optimizer"):
        load_trainer_state(folder, opt3)
    assert_same(opt.state_dict(), before, "optimizer untouched by failed loads")

    (folder / "trainer_state" / "state.json").write_text("[3]")
    with pytest.raises(ValueError, match="state.json: expected a JSON object"):
        load_trainer_state(folder)
    (folder / "trainer_state" / "optimizer.safetensors").write_bytes(b"garbage")
    (folder / "trainer_state" / "state.json").write_text('{"step": 1, "epoch": 0, "samples_seen": 0}')
    with pytest.raises(ValueError, match="optimizer.safetensors: not a readable safetensors file"):
        load_trainer_state(folder, opt)

    plain = weights_only(tmp_path, 2)
    with pytest.raises(FileNotFoundError, match="weights-only checkpoint cannot resume"):
        load_trainer_state(plain)


def test_module_never_uses_pickle():
    for module in (ck, checkpoint_files, weights):  # the writer, the folder's contract, the weights' files
        source = Path(module.__file__).read_text()
        for word in ("torch.save", "torch.load", "pickle"):
            assert word not in source, (module.__name__, word)


@pytest.mark.gpu
def test_cuda_model_and_rng_round_trip(tmp_path):
    model = nn.Linear(3, 3).cuda()
    opt = torch.optim.AdamW(model.parameters(), lr=0.1)
    model(torch.randn(2, 3, device="cuda")).sum().backward()
    opt.step()
    folder = save_checkpoint(tmp_path, 1, model=model, model_config={}, exp_config={}, optimizer=opt)
    expected = torch.rand(4, device="cuda")
    torch.cuda.manual_seed_all(99)
    model2 = nn.Linear(3, 3).cuda()
    opt2 = torch.optim.AdamW(model2.parameters(), lr=0.1)
    load_model_weights(folder, model2)
    load_trainer_state(folder, opt2)
    assert torch.equal(torch.rand(4, device="cuda"), expected)
    assert torch.equal(model2.weight, model.weight) and model2.weight.device.type == "cuda"
    assert_same(opt2.state_dict(), opt.state_dict(), "optimizer")
