"""Training end to end on data collected in a twin: checkpoints, metrics, bit-exact resume, reload."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dexvla.exp import CogACTConfig, CogACTExp, DataConfig, MemVLAConfig, MemVLAExp, TrainerConfig, VLMConfig
from dexvla.config import ConfigError
from dexvla.exp import load_exp
from dexvla.policies.runtime import Observation, Policy
from dexvla.train.checkpoint import list_checkpoints


@dataclass
class TinyCogACT(CogACTExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
        max_steps=6, batch_size=4, save_every=3, log_every=1, progress=False, tensorboard=False))
    data: DataConfig = field(default_factory=lambda: DataConfig(num_workers=0))
    model: CogACTConfig = field(default_factory=lambda: CogACTConfig(
        vlm=VLMConfig(image_size=32), dit_size="tiny", horizon=4, repeated_diffusion_steps=2))


class Interrupt(Exception):
    pass


class StopAt:
    """A callback that kills the run after the checkpoint of ``step``."""

    def __init__(self, step: int):
        self.step = step

    def on_checkpoint(self, step: int, path: Path) -> None:
        if step == self.step:
            raise Interrupt(step)


def make_exp(cls, dataset: Path, out: Path, **trainer):
    exp = cls()
    exp.data.dataset_path = str(dataset)
    exp.trainer.output_dir = str(out)
    for k, v in trainer.items():
        setattr(exp.trainer, k, v)
    exp.optimizer.lr = 1e-3
    return exp


def losses(out: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if "loss" in r}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_train_writes_checkpoints_and_metrics(twin_dataset, tmp_path):
    exp = make_exp(TinyCogACT, twin_dataset, tmp_path / "run", save_total_limit=0)
    final = exp.train()
    assert final.name == "checkpoint-00000006"
    assert [p.name for p in list_checkpoints(tmp_path / "run")] == ["checkpoint-00000003", "checkpoint-00000006"]
    for name in ("model.safetensors", "config.json", "exp.json", "norm_stats.json", "tokenizer_config.json",
                 "trainer_state/state.json"):
        assert (final / name).exists(), name
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert all(np.isfinite(r["loss"]) and r["lr"] > 0 and r["samples_per_s"] > 0 for r in rows)
    loaded, saved = load_exp(final)
    assert type(loaded) is TinyCogACT and loaded.model == exp.model and saved.dataset.cameras


def test_resume_is_bit_exact(twin_dataset, tmp_path):
    straight = make_exp(TinyCogACT, twin_dataset, tmp_path / "a")
    straight.train()

    broken = make_exp(TinyCogACT, twin_dataset, tmp_path / "b")
    broken.callbacks = lambda: [StopAt(3)]
    with pytest.raises(Interrupt):
        broken.train()
    resumed = make_exp(TinyCogACT, twin_dataset, tmp_path / "b")
    resumed.train(resume=True)

    la, lb = losses(tmp_path / "a"), losses(tmp_path / "b")
    assert la == lb  # every step's loss, before and after the interruption, bit for bit
    wa = load_file(str(tmp_path / "a" / "checkpoint-00000006" / "model.safetensors"))
    wb = load_file(str(tmp_path / "b" / "checkpoint-00000006" / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_resume_logs_each_step_once(twin_dataset, tmp_path):
    """A run killed after logging steps past its last checkpoint: resuming cuts metrics.jsonl back to the
    checkpoint's step (atomically, a torn last line included), so each step is logged once, in order."""
    from dexvla.train.loop import cut_metrics

    out = tmp_path / "run"
    make_exp(TinyCogACT, twin_dataset, out, save_every=4, save_total_limit=0).train()
    metrics = out / "metrics.jsonl"
    first = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert [r["step"] for r in first] == [1, 2, 3, 4, 5, 6]
    # killed while appending step 6's line, before its checkpoint: steps 5 and 6 are logged, 4 is saved
    shutil.rmtree(out / "checkpoint-00000006")
    text = metrics.read_text()
    metrics.write_text(text[: text.rindex("\n", 0, -1) + 1 + 20])
    make_exp(TinyCogACT, twin_dataset, out, save_every=4, save_total_limit=0).train(resume=True)
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert [r["loss"] for r in rows] == [r["loss"] for r in first]  # 5 and 6 done again, bit for bit
    assert not [p for p in out.iterdir() if ".tmp-" in p.name]

    metrics.write_text('{"step": 1, "loss": 1.0}\n{"loss": 2.0}\n')
    with pytest.raises(ValueError, match=r"metrics\.jsonl:2: not a metrics line \(no integer 'step'\)"):
        cut_metrics(metrics, 1)


def test_checkpoint_reload_gives_identical_actions(twin_dataset, tmp_path):
    from dexvla.data.reader import DexdataReader

    exp = make_exp(TinyCogACT, twin_dataset, tmp_path / "run", max_steps=3)
    final = exp.train()
    reader = DexdataReader(twin_dataset)
    s = reader.sample(0, 5, image_keys=[c.key for c in reader.meta.cameras])
    obs = Observation(images={c.name: s["images"][c.key] for c in reader.meta.cameras}, state=s["state"],
                      prompt=s["prompt"])
    chunks = []
    for _ in range(2):
        policy = Policy.from_checkpoint(final, device="cpu", seed=7)
        chunks.append(policy.act(obs))
    a, b = chunks
    assert a.actions.shape == (4, reader.meta.action_dim) and a.meaning == "absolute"
    assert a.gripper_dims == reader.meta.non_delta_dims
    np.testing.assert_array_equal(a.actions, b.actions)
    with pytest.raises(KeyError, match="lacks camera"):
        policy.act(Observation(images={}, state=s["state"], prompt="x"))
    with pytest.raises(ValueError, match="state has 3 dims"):
        policy.act(Observation(images=obs.images, state=np.zeros(3), prompt="x"))


def test_memvla_trains_on_frame_groups(twin_dataset, tmp_path):
    @dataclass
    class TinyMem(MemVLAExp):
        trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(
            max_steps=2, batch_size=4, save_every=2, log_every=1, progress=False, tensorboard=False))
        data: DataConfig = field(default_factory=lambda: DataConfig(num_workers=0))
        model: MemVLAConfig = field(default_factory=lambda: MemVLAConfig(
            vlm=VLMConfig(image_size=32), dit_size="tiny", horizon=4, group_size=2, per_tokens=2))

    exp = make_exp(TinyMem, twin_dataset, tmp_path / "mem")
    final = exp.train()
    policy = Policy.from_checkpoint(final, device="cpu")
    from dexvla.data.reader import DexdataReader

    reader = DexdataReader(twin_dataset)
    s = reader.sample(0, 0, image_keys=[c.key for c in reader.meta.cameras])
    obs = Observation(images=s["images"], state=s["state"], prompt=s["prompt"], step=0)
    batch = policy.batch([obs])

    def predict():
        return policy.model.predict(batch, generator=torch.Generator().manual_seed(0))

    first = predict()
    assert len(policy.model.memory.bank) == 1
    predict()  # the same frame again: recalled from memory, not stored (a stride of frames has not passed)
    assert len(policy.model.memory.bank) == 1
    batch["frame"] = torch.tensor([3])
    predict()
    assert len(policy.model.memory.bank) == 1
    batch["frame"] = torch.tensor([4])  # model.memory_stride None: the horizon, 4 frames
    predict()
    assert len(policy.model.memory.bank) == 2
    policy.reset()
    batch["frame"] = torch.tensor([0])
    assert len(policy.model.memory.bank) == 0
    torch.testing.assert_close(predict(), first, rtol=0, atol=0)
    assert policy.act(obs).actions.shape == (4, reader.meta.action_dim)
    # the training groups: two frames one stride (the horizon) apart, from each of an episode's first 4 frames
    groups = exp.build_sampler(reader, None).groups
    lengths = [ep.frames for ep in reader.episodes]
    starts = np.cumsum([0, *lengths[:-1]])
    assert sorted(a for a, _ in groups) == [s + f for s in starts for f in range(4)]
    assert all(b - a == 4 for a, b in groups)
    exp.model.group_start = "any"  # from every start that leaves room
    groups = exp.build_sampler(reader, None).groups
    assert len(groups) == sum(n - 4 for n in lengths) and all(b - a == 4 for a, b in groups)
    exp.model.memory_stride = 1  # consecutive frames tile each episode
    groups = exp.build_sampler(reader, None).groups
    assert all(b - a == 1 for a, b in groups) and len(groups) == sum((n + 1) // 2 for n in lengths)
    exp.model.memory_stride = 1000
    with pytest.raises(ConfigError, match="no episode has the 1001 frames a group spans"):
        exp.build_sampler(reader, None)
    exp.model.memory_stride, exp.model.group_start = None, "episode"
    for field_name, value, message in [("group_start", "middle", "model.group_start must be one of"),
                                       ("memory_stride", 0, "model.memory_stride must be >= 1 or None"),
                                       ("fusion", "mean", "model.fusion must be one of")]:
        with pytest.raises(ValueError, match=message):
            MemVLAConfig(**{field_name: value})
    exp.trainer.batch_size = 3
    with pytest.raises(ValueError, match="multiple of model.group_size"):
        exp.build_sampler(reader, None)


def test_resume_without_a_checkpoint_is_refused(twin_dataset, tmp_path):
    exp = make_exp(TinyCogACT, twin_dataset, tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match=r"--resume: no checkpoint under .*empty.*without --resume"):
        exp.train(resume=True)
    assert not (tmp_path / "empty" / "metrics.jsonl").exists()  # nothing trained


def test_norm_stats_without_state_statistics_are_refused(twin_dataset, tmp_path):
    from dexvla.data.errors import DexdataError
    from dexvla.data.stats import compute_norm_stats
    from dexvla.exp.base import DatasetInfo

    exp = make_exp(TinyCogACT, twin_dataset, tmp_path / "run")
    reader = exp.open_dataset()
    stats = compute_norm_stats(reader, action_mode=exp.action.mode, horizon=exp.model.horizon, progress=False)
    del stats.stats["state"]
    with pytest.raises(DexdataError, match=r"norm_stats.json: has no 'state' statistics.*unnormalized"):
        exp.build_pipeline(stats, DatasetInfo.of(reader, [c.key for c in reader.meta.cameras]))


def test_resuming_without_optimizer_state_says_so(twin_dataset, tmp_path, caplog):
    """A checkpoint without optimizer state (what FSDP runs save) resumes with fresh moments, and says so."""
    from dexvla.checkpoint_files import write_manifest

    broken = make_exp(TinyCogACT, twin_dataset, tmp_path / "run")
    broken.callbacks = lambda: [StopAt(3)]
    with pytest.raises(Interrupt):
        broken.train()
    folder = tmp_path / "run" / "checkpoint-00000003"
    for name in ("optimizer.json", "optimizer.safetensors"):
        (folder / "trainer_state" / name).unlink()
    write_manifest(folder)  # as saved: the manifest lists what the folder holds
    with caplog.at_level("WARNING", logger="dexvla.train"):
        make_exp(TinyCogACT, twin_dataset, tmp_path / "run").train(resume=True)
    assert "holds no optimizer state: resuming with fresh optimizer moments" in caplog.text


def test_the_loaders_worker_processes_are_stopped_when_training_ends_or_fails(twin_dataset, tmp_path):
    """Persistent workers would otherwise outlive the run while anything (here the exception's traceback) holds the
    loader, and a process exiting first leaks their semaphores ("leaked semaphore objects" at exit)."""
    import multiprocessing

    exp = make_exp(TinyCogACT, twin_dataset, tmp_path / "run", max_steps=3, save_every=2)
    exp.data.num_workers = 1
    exp.callbacks = lambda: [StopAt(2)]
    with pytest.raises(Interrupt) as failed:
        exp.train()
    assert failed.value.args == (2,)
    assert multiprocessing.active_children() == []


def test_settings_that_cannot_work_together_are_one_line_from_the_exp_script(twin_dataset, tmp_path, capsys):
    """A MemoryVLA batch that splits its frame groups: the Exp script says so in one line naming both fields and
    exits 2 (no traceback), before training anything."""
    out = tmp_path / "mem"
    rc = MemVLAExp.main(["--set", f"data.dataset_path={twin_dataset}", "--set", f"trainer.output_dir={out}",
                         "--set", "trainer.batch_size=4", "--set", "model.group_size=8", "--set",
                         "data.num_workers=0", "--set", "model.vlm.image_size=32", "--set", "model.dit_size=tiny"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1] == "error: trainer.batch_size (4) must be a multiple of model.group_size (8)"
    assert "Traceback" not in "\n".join(err) and not (out / "metrics.jsonl").exists()


def test_a_readout_of_the_datas_views_is_resolved_saved_and_reloaded(twin_dataset, tmp_path):
    """``model.readout_views=-1`` becomes the number of views the data gives the model when training starts; the
    checkpoint records that number and reloads into a policy that reads its images through the readout."""
    from dexvla.data.reader import DexdataReader

    exp = make_exp(TinyCogACT, twin_dataset, tmp_path / "run", max_steps=2)
    exp.model.readout_views = -1
    final = exp.train()
    reader = DexdataReader(twin_dataset)
    views = len(reader.meta.cameras)
    assert json.loads((final / "config.json").read_text())["model"]["readout_views"] == views
    policy = Policy.from_checkpoint(final, device="cpu", seed=7)
    assert policy.model.readout.tokens == views * policy.model.vlm.tokens_per_image
    s = reader.sample(0, 5, image_keys=[c.key for c in reader.meta.cameras])
    obs = Observation(images={c.name: s["images"][c.key] for c in reader.meta.cameras}, state=s["state"],
                      prompt=s["prompt"])
    assert policy.act(obs).actions.shape == (4, reader.meta.action_dim)


def test_a_readout_of_other_views_than_the_data_gives_is_one_line_from_the_exp_script(twin_dataset, tmp_path, capsys):
    out = tmp_path / "ro"
    rc = TinyCogACT.main(["--set", f"data.dataset_path={twin_dataset}", "--set", f"trainer.output_dir={out}",
                          "--set", "model.readout_views=5"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error: model.readout_views is 5, the training data gives the model 2 views")
    assert "Traceback" not in "\n".join(err) and not (out / "metrics.jsonl").exists()
