"""Several datasets in one run, on data collected in the twins: Panda pick_cube and stack_cube (one arm, 7 dims) and
ALOHA handover (two arms, 14 dims) train one checkpoint; each keeps its arm layout, loss mask and norm stats, and
serving uses the right dataset's stats."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

from dexvla.checkpoint_files import CheckpointError, write_manifest
from dexvla.data.errors import DexdataError
from dexvla.data.reader import DexdataReader
from dexvla.data.stats import NormStats, compute_norm_stats
from dexvla.exp import CogACTConfig, CogACTExp, DataConfig, OFTConfig, OFTExp, Pi0Config, Pi0Exp, TrainerConfig
from dexvla.exp import VLMConfig, load_exp
from dexvla.exp.training_data import TrainingData, build_training_set
from dexvla.policies.checkpoint import read_checkpoint
from dexvla.policies.runtime import Observation, Policy
from dexvla.policies.processor import Processor

from ...twins import collect_twin

pytestmark = pytest.mark.usefixtures("one_torch_thread")
HORIZON = 4
TRAINER = dict(max_steps=3, batch_size=6, save_every=3, log_every=1, progress=False, tensorboard=False)
PANDA = list(range(7))
ALOHA = [*range(7), *range(8, 15)]  # the left arm in 0-6, the right arm in 8-14: slots 7 and 15 stay padding


@dataclass
class TinyCogACT(CogACTExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(**TRAINER))
    data: DataConfig = field(default_factory=lambda: DataConfig(num_workers=0))
    model: CogACTConfig = field(default_factory=lambda: CogACTConfig(
        vlm=VLMConfig(image_size=32), dit_size="tiny", horizon=HORIZON, repeated_diffusion_steps=2))


@dataclass
class TinyOFT(OFTExp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(**TRAINER))
    data: DataConfig = field(default_factory=lambda: DataConfig(num_workers=0))
    model: OFTConfig = field(default_factory=lambda: OFTConfig(vlm=VLMConfig(image_size=32), horizon=HORIZON))


@dataclass
class TinyPi0(Pi0Exp):
    trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(**TRAINER))
    data: DataConfig = field(default_factory=lambda: DataConfig(num_workers=0))
    model: Pi0Config = field(default_factory=lambda: Pi0Config(vlm=VLMConfig(image_size=32), horizon=HORIZON))


@pytest.fixture(scope="module")
def twin_data(twin_dataset, tmp_path_factory):
    """pick_cube (the session's, 3 episodes), stack_cube and aloha_handover (2 episodes each), 32 px views."""
    root = tmp_path_factory.mktemp("mixed")
    return {"pick_cube": twin_dataset, "stack_cube": collect_twin(root / "stack_cube", "stack_cube", episodes=2),
            "aloha_handover": collect_twin(root / "aloha_handover", "aloha_handover", episodes=2)}


def mixed_exp(cls, twin_data, out: Path, weights=(1.0, 1.0, 2.0)):
    exp = cls()
    exp.data.datasets = [
        {"path": str(twin_data["pick_cube"]), "weight": weights[0]},
        {"path": str(twin_data["stack_cube"]), "weight": weights[1]},
        # ALOHA has three views, the Panda data two: it gives the model its top and right-wrist views
        {"path": str(twin_data["aloha_handover"]), "weight": weights[2], "image_keys": ["top", "right_wrist"]}]
    exp.trainer.output_dir = str(out)
    exp.optimizer.lr = 1e-3
    return exp


@pytest.fixture(scope="module")
def mixed_checkpoint(twin_data, tmp_path_factory):
    """A tiny CogACT trained 3 steps on the three datasets in one run."""
    out = tmp_path_factory.mktemp("mixed_run")
    return mixed_exp(TinyCogACT, twin_data, out).train(), out


def observation(dataset: Path, cameras: dict[str, str], ep: int = 0, t: int = 3) -> Observation:
    reader = DexdataReader(dataset)
    s = reader.sample(ep, t, image_keys=list(cameras.values()))
    return Observation(images={name: s["images"][key] for name, key in cameras.items()}, state=s["state"],
                       prompt=s["prompt"])


def test_three_datasets_of_two_robots_train_one_checkpoint_with_each_ones_stats(twin_data, mixed_checkpoint):
    final, out = mixed_checkpoint
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3] and all(np.isfinite(r["loss"]) for r in rows)
    files = ["norm_stats.json", "norm_stats.stack_cube.json", "norm_stats.aloha_handover.json"]
    assert all((final / f).is_file() for f in files)
    manifest = json.loads((final / "manifest.json").read_text())["files"]
    assert all(f in manifest for f in files)

    exp_json = json.loads((final / "exp.json").read_text())
    datasets = exp_json["datasets"]
    assert [d["name"] for d in datasets] == ["pick_cube", "stack_cube", "aloha_handover"]
    assert exp_json["dataset"] == datasets[0]  # what a reader of one dataset sees: the first one
    assert [d["action_index"] for d in datasets] == [PANDA, PANDA, ALOHA]
    assert [d["state_index"] for d in datasets] == [PANDA, PANDA, ALOHA]
    assert [d["robot"] for d in datasets] == ["panda", "panda", "aloha"]
    assert list(datasets[2]["cameras"]) == ["top", "right_wrist"]
    assert set(datasets[1]["prompts"]) == set(DexdataReader(twin_data["stack_cube"]).prompts())

    ck = read_checkpoint(final, verify=True)
    assert [info.name for info, _ in ck.datasets] == ["pick_cube", "stack_cube", "aloha_handover"]
    for (info, stats), name in zip(ck.datasets, ["pick_cube", "stack_cube", "aloha_handover"]):
        own = compute_norm_stats(DexdataReader(twin_data[name]), action_mode="delta", horizon=HORIZON,
                                 progress=False)  # each dataset's own statistics, as one run of it computes them
        for key in ("state", "action", "stored_action"):
            np.testing.assert_array_equal(stats.stats[key].q99, own.stats[key].q99)
            np.testing.assert_array_equal(stats.stats[key].mean, own.stats[key].mean)
    loaded, _ = load_exp(final)
    assert [e.name for e in loaded.data.entries()] == ["pick_cube", "stack_cube", "aloha_handover"]


def test_each_robot_is_served_with_its_own_dims_and_stats(twin_data, mixed_checkpoint, tmp_path):
    final, _ = mixed_checkpoint
    panda = Policy.from_checkpoint(final, device="cpu", seed=1)  # the default: the first dataset
    aloha = Policy.from_checkpoint(final, device="cpu", seed=1, dataset="aloha")  # by robot (or by name)
    assert (panda.info().robot, panda.info().action_dim, panda.info().cameras) == ("panda", 7, ["front", "wrist"])
    assert (aloha.info().robot, aloha.info().action_dim, aloha.info().gripper_dims) == ("aloha", 14, [6, 13])
    obs_a = observation(twin_data["aloha_handover"], aloha.cameras)
    chunk = aloha.act(obs_a)
    assert chunk.actions.shape == (HORIZON, 14) and np.isfinite(chunk.actions).all()
    assert panda.act(observation(twin_data["pick_cube"], panda.cameras)).actions.shape == (HORIZON, 7)
    with pytest.raises(CheckpointError, match=r"no dataset or robot 'ur5e' \(it trained on pick_cube \(panda\), "
                                              r"stack_cube \(panda\), aloha_handover \(aloha\)\)"):
        Policy.from_checkpoint(final, device="cpu", dataset="ur5e")
    by_robot = Policy.from_checkpoint(final, device="cpu", dataset="panda")  # the first of the robot's datasets
    assert [st.info.name for st in by_robot.stages] == ["pick_cube", "stack_cube"]

    # the ALOHA dataset's stats file is what its chunks are denormalized with, and only its chunks
    edited = tmp_path / "edited"
    shutil.copytree(final, edited)
    path = edited / "norm_stats.aloha_handover.json"
    doc = json.loads(path.read_text())
    for key in ("q01", "q99", "min", "max", "mean"):
        doc["norm_stats"]["action"][key] = [v + 0.25 for v in doc["norm_stats"]["action"][key]]
    path.write_text(json.dumps(doc))
    write_manifest(edited)
    shifted = Policy.from_checkpoint(edited, device="cpu", seed=1, dataset="aloha_handover").act(obs_a).actions
    arm = [i for i in range(14) if i not in (6, 13)]  # (grippers are clipped to the data's range)
    assert np.all(np.abs(shifted[:, arm] - chunk.actions[:, arm]) > 0.1)
    obs_p = observation(twin_data["pick_cube"], panda.cameras)
    np.testing.assert_array_equal(Policy.from_checkpoint(edited, device="cpu", seed=1).act(obs_p).actions,
                                  Policy.from_checkpoint(final, device="cpu", seed=1).act(obs_p).actions)


def test_a_request_takes_the_stats_of_the_dataset_its_prompt_comes_from(twin_data, mixed_checkpoint):
    """One robot's datasets (pick_cube, stack_cube) are served together: a stack_cube prompt is normalized and
    denormalized with stack_cube's stats, an unknown prompt with the served dataset's."""
    final, _ = mixed_checkpoint
    served = Policy.from_checkpoint(final, device="cpu", seed=1)
    assert [st.info.name for st in served.stages] == ["pick_cube", "stack_cube"]  # ALOHA's dims differ: not here
    obs = observation(twin_data["stack_cube"], served.cameras)
    assert served.stages_for(obs).info.name == "stack_cube"
    unknown = Observation(obs.images, obs.state, "do a little dance")
    assert served.stages_for(unknown).info.name == "pick_cube"
    stack = Policy.from_checkpoint(final, device="cpu", seed=1, dataset="stack_cube").act(obs).actions
    np.testing.assert_array_equal(served.act(obs).actions, stack)
    pick = Policy.from_checkpoint(final, device="cpu", seed=1).act(Observation(obs.images, obs.state, "x")).actions
    assert not np.allclose(stack, pick)  # the two datasets' stats differ: the prompt's choice shows


def test_a_served_http_request_for_aloha(twin_data, mixed_checkpoint):
    """``dexvla serve --dataset aloha_handover``'s loading, behind the real HTTP server: /v1/info describes ALOHA
    and a request with its 14-dim state gets a 14-dim chunk."""
    from dexvla.serve.cli import add_parser, load_servable
    from dexvla.serve.client import PolicyClient
    from dexvla.serve.server import PolicyServer, ServeConfig
    import argparse

    final, _ = mixed_checkpoint
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    args = parser.parse_args(["serve", str(final), "--device", "cpu", "--dataset", "aloha_handover"])
    server = PolicyServer(load_servable(args), ServeConfig(port=0)).start()
    try:
        client = PolicyClient(server.url)
        info = client.info()
        assert (info.robot, info.action_dim, info.state_dim, info.cameras) == ("aloha", 14, 14, ["top", "right_wrist"])
        obs = observation(twin_data["aloha_handover"], {"top": "images_1", "right_wrist": "images_3"})
        chunk, _ = client.act(obs)
        assert chunk.actions.shape == (HORIZON, 14) and chunk.gripper_dims == [6, 13]
        client.close()
    finally:
        server.close()


def mixed_batch(exp, out: Path, only_first: bool = False) -> tuple[dict, torch.nn.Module]:
    """A training batch of the Exp's datasets as the loader gives it (each sample through its own dataset's
    pipeline), and the policy."""
    data = TrainingData.open(exp)
    data.write_stats(exp, out)
    data.load(exp, out)
    tokenizer = exp.build_tokenizer(data.readers)
    torch.manual_seed(0)
    policy = exp.build_policy(tokenizer)
    dataset, sampler, processor = build_training_set(exp, data, tokenizer, policy, None)
    assert isinstance(processor, Processor)
    picks = list(sampler)[:12] if not only_first else list(range(0, data.readers[0].__len__(), 7))[:6]
    return processor.collate([dataset[i] for i in picks]), policy


def head_weight(policy) -> torch.Tensor:
    """The action head's output weights: one row per slot of the padded action vector."""
    return {"cogact": lambda: policy.head.final.linear.weight, "oft": lambda: policy.head.out[1].weight,
            "pi0": lambda: policy.action_out.weight}[policy.name]()


@pytest.mark.parametrize("cls", [TinyCogACT, TinyOFT, TinyPi0], ids=["cogact", "oft", "pi0"])
def test_padded_slots_get_no_gradient(twin_data, tmp_path, cls):
    """Through the real pipelines of a mixed batch, the action head's output rows of slots that no sample of the
    batch fills get exactly zero gradient; ALOHA's right-arm slots 8-14 get some only from ALOHA samples."""
    exp = mixed_exp(cls, twin_data, tmp_path / "run")
    batch, policy = mixed_batch(exp, tmp_path / "run")
    masks = batch["action_dim_mask"]
    assert {tuple(np.flatnonzero(m).tolist()) for m in masks.numpy()} == {tuple(PANDA), tuple(ALOHA)}
    w = head_weight(policy)
    with torch.no_grad():  # the zero-initialized output layers, made random: every row reaches the loss
        w.normal_(0.0, 0.05)
    torch.manual_seed(0)
    policy(batch)[0].backward()
    rows = w.grad.abs().sum(1)
    assert rows[[7, 15]].tolist() == [0.0, 0.0]
    assert (rows[ALOHA] > 0).all()

    panda_only, policy = mixed_batch(exp, tmp_path / "run", only_first=True)
    assert not panda_only["action_dim_mask"][:, 7:].any()
    w = head_weight(policy)
    with torch.no_grad():
        w.normal_(0.0, 0.05)
    policy(panda_only)[0].backward()
    rows = w.grad.abs().sum(1)
    assert rows[7:].abs().sum() == 0.0 and (rows[:7] > 0).all()


def test_datasets_giving_different_numbers_of_views_are_refused(twin_data, tmp_path):
    exp = mixed_exp(TinyCogACT, twin_data, tmp_path / "run")
    del exp.data.datasets[2]["image_keys"]
    with pytest.raises(DexdataError, match=r"data\.datasets\[2\] \(.*aloha_handover\): gives the model 3 views \(top, "
                                         r"left_wrist, right_wrist\), data\.datasets\[0\] 2 \(front, wrist\): set "
                                         r"data\.datasets\[2\]\.image_keys to 2 of its cameras"):
        data = TrainingData.open(exp)
        data.write_stats(exp, tmp_path / "run")
        data.load(exp, tmp_path / "run")
    exp.data.image_keys = ["front", "wrist"]  # names every dataset must have: ALOHA's are others
    with pytest.raises(DexdataError, match=r"aloha_handover/meta\.json: no camera 'front' \(data\.image_keys names "
                                           r"it\); its cameras are \['top', 'left_wrist', 'right_wrist'\]"):
        data.load(exp, tmp_path / "run")


def test_one_dataset_runs_keep_their_checkpoint_format(twin_data, tmp_path):
    """``data.dataset_path`` trains as before: one norm_stats.json, no ``datasets`` in exp.json; ALOHA alone lies in
    both halves too, and its stats serve it."""
    exp = TinyCogACT()
    exp.data.dataset_path = str(twin_data["aloha_handover"])
    exp.data.image_keys = ["top", "left_wrist"]
    exp.trainer.output_dir = str(tmp_path / "run")
    exp.trainer.max_steps = exp.trainer.save_every = 1
    final = exp.train()
    exp_json = json.loads((final / "exp.json").read_text())
    assert "datasets" not in exp_json and exp_json["dataset"]["action_index"] == ALOHA
    assert sorted(p.name for p in final.glob("norm_stats*.json")) == ["norm_stats.json"]
    ck = read_checkpoint(final)
    assert len(ck.datasets) == 1 and ck.serving("aloha").dataset.name == "aloha_handover"
    stats = NormStats.load(final / "norm_stats.json")
    assert stats.stats["action"].dim == 14


def test_fast_action_tokens_are_fitted_on_every_dataset(twin_data, tmp_path):
    """The discrete policy on FAST tokens: one vocabulary over the chunks of both robots' datasets (7 and 14 dims),
    and each robot served from the checkpoint."""
    from dexvla.exp import DiscreteConfig, DiscreteExp
    from dexvla.models.fast import FastTokenizer

    @dataclass
    class TinyFast(DiscreteExp):
        trainer: TrainerConfig = field(default_factory=lambda: TrainerConfig(**{**TRAINER, "max_steps": 1,
                                                                                 "save_every": 1}))
        data: DataConfig = field(default_factory=lambda: DataConfig(num_workers=0))
        model: DiscreteConfig = field(default_factory=lambda: DiscreteConfig(
            vlm=VLMConfig(image_size=32), horizon=HORIZON, action_tokenizer="fast"))

    from dexvla.models.fast import dataset_chunks

    exp = mixed_exp(TinyFast, twin_data, tmp_path / "run")
    del exp.data.datasets[1]  # pick_cube (weight 1) and aloha_handover (weight 2)
    exp.model.fast.max_tokens = 32
    final = exp.train()
    data = TrainingData.open(exp)
    data.load(exp, tmp_path / "run")
    n = exp.model.fast.fit_chunks
    chunks = [c for r, s, i, share in zip(data.readers, data.stats, data.infos, (1 / 3, 2 / 3))
              for c in dataset_chunks(r, exp.build_pipeline(s, i), max(1, round(n * share)), exp.trainer.seed)]
    assert {c.shape[1] for c in chunks} == {7, 14}
    assert FastTokenizer.load(final).to_json() == FastTokenizer.fit(chunks, exp.model.fast).to_json()
    for name, dims in (("pick_cube", 7), ("aloha_handover", 14)):
        policy = Policy.from_checkpoint(final, device="cpu", dataset=name)
        chunk = policy.act(observation(twin_data[name], policy.cameras))
        assert chunk.actions.shape == (HORIZON, dims)


def test_a_mixed_run_resumes_bit_exact(twin_data, tmp_path):
    """The weighted draws are a function of the seed and the epoch: a run interrupted after its checkpoint and
    resumed trains on the same samples, every step's loss bit for bit."""
    from .test_train import Interrupt, StopAt, losses

    def run(out: Path, resume: bool = False, stop: int | None = None):
        exp = mixed_exp(TinyCogACT, twin_data, out)
        exp.trainer.max_steps, exp.trainer.save_every = 4, 2
        if stop is not None:
            exp.callbacks = lambda: [StopAt(stop)]
        return exp.train(resume=resume)

    run(tmp_path / "a")
    with pytest.raises(Interrupt):
        run(tmp_path / "b", stop=2)
    run(tmp_path / "b", resume=True)
    assert losses(tmp_path / "a") == losses(tmp_path / "b") and len(losses(tmp_path / "a")) == 4


@pytest.mark.slow
def test_two_process_ddp_on_a_mix_matches_one_process(twin_data, tmp_path):
    """``torchrun --nproc_per_node=2`` (gloo) on two datasets given by --set: the ranks take turns through the one
    weighted sequence, so their union is the one process's batch of twice the size: the same losses."""
    import os
    import socket
    import subprocess
    import sys

    example = Path(__file__).resolve().parents[3] / "examples" / "oft_pick_cube_exp.py"
    datasets = json.dumps([{"path": str(twin_data["pick_cube"])}, {"path": str(twin_data["aloha_handover"]),
                                                                   "weight": 2, "image_keys": ["top", "right_wrist"]}])

    def train(out: Path, batch: int, *launch: str) -> list[float]:
        sets = ["data.dataset_path=", f"data.datasets={datasets}", f"trainer.output_dir={out}", "trainer.max_steps=2",
                f"trainer.batch_size={batch}", "trainer.save_every=2", "trainer.log_every=1", "trainer.progress=false",
                "data.num_workers=0", "model.vlm.image_size=32", "trainer.device=cpu"]
        cmd = [sys.executable, *launch, str(example), "--task", "train", *[a for s in sets for a in ("--set", s)]]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
        assert res.returncode == 0, res.stderr[-3000:]
        assert (out / "checkpoint-00000002" / "norm_stats.aloha_handover.json").is_file()
        return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    single = train(tmp_path / "one", 4)
    ddp = train(tmp_path / "ddp", 2, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={port}")
    assert ddp == pytest.approx(single, rel=1e-4)


def test_a_dataset_s_slots_can_be_set_and_bad_ones_are_refused(twin_data, tmp_path):
    exp = mixed_exp(TinyCogACT, twin_data, tmp_path / "run")
    exp.data.datasets[1]["pad_index"] = list(range(8, 15))  # stack_cube's arm in the right half, its state too
    data = TrainingData.open(exp)
    data.write_stats(exp, tmp_path / "run")
    data.load(exp, tmp_path / "run")
    assert [(i.action_index, i.state_index) for i in data.infos] == [
        (PANDA, PANDA), (list(range(8, 15)), list(range(8, 15))), (ALOHA, ALOHA)]
    exp.data.datasets[2]["pad_index"] = PANDA
    with pytest.raises(DexdataError, match=r"aloha_handover/meta\.json: data\.datasets\[2\]\.pad_index \[0, 1, 2, 3, "
                                           r"4, 5, 6\] does not place its 14 dims in the model's 16 slots"):
        data.load(exp, tmp_path / "run")


def test_dostwins_evaluates_each_robot_of_a_mixed_checkpoint(mixed_checkpoint, tmp_path, capsys):
    """`dostwins eval CKPT --dataset aloha` scores the checkpoint's ALOHA dataset on the handover (its 14 dims, two
    wrist-and-top views), recorded as a submission of its own; a dataset it never trained on is one line."""
    from dostwins.cli import main as dostwins_main
    from dostwins.eval.results import read_records

    final, _ = mixed_checkpoint
    out = tmp_path / "aloha"
    rc = dostwins_main(["eval", str(final), "--dataset", "aloha", "--in-process", "--device", "cpu", "--suite",
                        "task:aloha_handover", "--episodes", "1", "--max-steps", "4", "--no-video", "--out", str(out)])
    assert rc == 0
    (rec,) = read_records(out).values()
    assert (rec["task"], rec["robot"], rec["steps"]) == ("aloha_handover", "aloha", 4)
    assert json.loads((out / "eval.json").read_text())["submission"].endswith("--dataset aloha")
    capsys.readouterr()
    rc = dostwins_main(["eval", str(final), "--dataset", "ur5e", "--in-process", "--device", "cpu", "--suite",
                        "task:pick_cube", "--episodes", "1", "--max-steps", "2", "--no-video", "--out",
                        str(tmp_path / "ur5e")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "no dataset or robot 'ur5e'" in err[-1] and "Traceback" not in "\n".join(err)
