"""dexvla.train.dist: single-process behaviour, index sharding, and real multi-process DDP / FSDP2 runs."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from dexvla.train import dist

from ._ddp_worker import reference_grads

WORKER = Path(__file__).with_name("_ddp_worker.py")
REPO = Path(__file__).resolve().parents[3]
ENV_VARS = ("RANK", "LOCAL_RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


def info(rank: int = 0, world_size: int = 1) -> dist.DistInfo:
    return dist.DistInfo(rank=rank, local_rank=rank, world_size=world_size, device=torch.device("cpu"),
                         backend="gloo" if world_size > 1 else None)


@pytest.fixture
def single_process(monkeypatch):
    for name in ENV_VARS:
        monkeypatch.delenv(name, raising=False)
    dist.teardown()
    yield
    dist.teardown()


# ---- one process ------------------------------------------------------------------------------------------------


def test_setup_single_process(single_process):
    got = dist.setup("cpu")
    assert got == dist.DistInfo(0, 0, 1, torch.device("cpu"), None)
    assert got.is_main and not got.distributed
    assert not torch.distributed.is_initialized()
    assert dist.setup("auto") is got  # idempotent
    dist.teardown()
    auto = dist.setup()
    assert auto.device == (torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu"))
    assert auto.backend is None


def test_setup_rejects_bad_device(single_process):
    with pytest.raises(ValueError, match="device must be one of"):
        dist.setup("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA is not available"):
            dist.setup("cuda")


def test_wrap_model_single_process_is_identity(single_process):
    one = dist.setup("cpu")
    model = nn.Linear(3, 2)
    for strategy in ("ddp", "fsdp"):
        wrapped = dist.wrap_model(model, one, strategy, mixed_precision=torch.bfloat16)
        assert wrapped is model and dist.unwrap(wrapped) is model
    with pytest.raises(ValueError, match="unknown strategy"):
        dist.wrap_model(model, one, "zero3")


def test_single_process_collectives_are_identity():
    one = info()
    assert dist.all_reduce_mean({"loss": 1.5, "n": 2}, one) == {"loss": 1.5, "n": 2.0}
    assert dist.broadcast_json({"a": (1, 2)}, one) == {"a": [1, 2]}
    dist.barrier(one)


def test_rank_zero_only(single_process, monkeypatch, capsys):
    calls = []
    fn = dist.rank_zero_only(lambda x: calls.append(x) or x)
    assert fn(3) == 3
    dist.log("hello")
    monkeypatch.setenv("RANK", "1")  # read at call time, from the env before setup()
    assert fn(4) is None
    dist.log("hidden")
    assert calls == [3] and capsys.readouterr().out == "hello\n"


def test_seed_everything_per_rank():
    draws = []
    for rank in (0, 1, 0):
        dist.seed_everything(7, info(rank, 2))
        draws.append(torch.rand(2))
    assert torch.equal(draws[0], draws[2]) and not torch.equal(draws[0], draws[1])


# ---- sharding ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n,ws", [(10, 3), (12, 4), (7, 2), (2, 3), (1, 1)])
@pytest.mark.parametrize("drop_last", [True, False])
def test_shard_indices_partition(n, ws, drop_last):
    shards = [dist.shard_indices(n, info(r, ws), seed=0, epoch=0, drop_last=drop_last) for r in range(ws)]
    lengths = {len(s) for s in shards}
    assert len(lengths) == 1  # every rank runs the same number of steps
    flat = [i for s in shards for i in s]
    if drop_last:
        assert len(flat) == (n // ws) * ws and len(set(flat)) == len(flat)  # disjoint
    else:
        # padded by repeating the permutation's start: covers everything, at most ws - 1 repeats
        assert set(flat) == set(range(n)) and len(flat) == -(-n // ws) * ws
        assert len(flat) - len(set(flat)) <= ws - 1
    assert set(flat) <= set(range(n))


def test_shard_indices_deterministic_and_per_epoch():
    two = info(0, 2)
    a = dist.shard_indices(100, two, seed=1, epoch=0)
    assert a == dist.shard_indices(100, two, seed=1, epoch=0)
    assert a != dist.shard_indices(100, two, seed=1, epoch=1)
    assert dist.shard_indices(6, two, seed=1, epoch=4, shuffle=False) == [0, 2, 4]


def test_sharded_sampler():
    samplers = [dist.ShardedSampler(9, info(r, 2), seed=2, drop_last=False) for r in range(2)]
    epochs = []
    for epoch in range(2):
        for s in samplers:
            s.set_epoch(epoch)
        got = [list(s) for s in samplers]
        assert [len(g) for g in got] == [len(s) for s in samplers] == [5, 5]
        assert set(got[0]) | set(got[1]) == set(range(9))
        assert got[0] == dist.shard_indices(9, info(0, 2), seed=2, epoch=epoch, drop_last=False)
        epochs.append(got)
    assert epochs[0] != epochs[1]


def test_grouped_sharded_sampler():
    groups = [list(range(start, start + 3)) for start in range(0, 30, 3)] + [[30, 31, 32]]  # 11 groups of 3
    samplers = [dist.GroupedShardedSampler(groups, info(r, 2), seed=0) for r in range(2)]
    seen = []
    for s in samplers:
        s.set_epoch(3)
        idx = list(s)
        assert len(idx) == len(s) == 15  # 11 groups -> 5 whole groups per rank
        chunks = [idx[i:i + 3] for i in range(0, len(idx), 3)]
        assert all(c in groups for c in chunks)  # each group yielded whole, in order
        assert chunks == s.rank_groups()
        seen.append(set(idx))
    assert not seen[0] & seen[1]  # disjoint across ranks
    at3 = samplers[0].rank_groups()
    samplers[0].set_epoch(4)
    assert samplers[0].rank_groups() != at3
    samplers[0].set_epoch(3)
    assert samplers[0].rank_groups() == at3  # deterministic


# ---- several processes ------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_ranks(mode: str, device: str, out: Path, world_size: int = 2, timeout: float = 120) -> list[dict]:
    """Run the worker on ``world_size`` real processes; fail with their stderr if any fails or hangs."""
    port = free_port()
    procs = []
    for rank in range(world_size):
        env = dict(os.environ, RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world_size),
                   MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), OMP_NUM_THREADS="1",
                   PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
        procs.append(subprocess.Popen([sys.executable, str(WORKER), mode, device, str(out)], env=env, cwd=REPO,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    errors = []
    for rank, p in enumerate(procs):
        try:
            _, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            _, err = p.communicate()
            errors.append(f"rank {rank} timed out after {timeout} s:\n{err}")
            continue
        if p.returncode != 0:
            errors.append(f"rank {rank} exited with {p.returncode}:\n{err}")
    if errors:
        pytest.fail("\n".join(errors))
    return [json.loads((out / f"rank{r}.json").read_text()) for r in range(world_size)]


def assert_grads_match(results: list[dict], key: str = "grads", atol: float = 1e-6) -> None:
    ref = reference_grads()
    for res in results:
        assert res[key].keys() == ref.keys()
        for name, g in ref.items():
            assert torch.allclose(torch.tensor(res[key][name]), torch.tensor(g), atol=atol), (res["rank"], name)


def check_ddp(results: list[dict], backend: str) -> None:
    assert [r["backend"] for r in results] == [backend, backend]
    assert {r["wrapper"] for r in results} == {"DistributedDataParallel"}
    assert {r["unwrapped"] for r in results} == {"MLP"}
    assert_grads_match(results)
    for r in results:
        assert r["mean"] == {"b": 2.0, "a": 0.5}
        assert r["from0"] == {"rank": 0, "items": [1, 2.5, None], "text": "héllo"}
        assert r["from1"]["rank"] == 1
    shards = [r["shard"] for r in results]
    assert len(shards[0]) == len(shards[1]) == 6 and set(shards[0]) | set(shards[1]) == set(range(11))
    assert results[0]["rand"] != results[1]["rand"]


def check_fsdp(results: list[dict], bf16_atol: float) -> None:
    if "skip" in results[0]:
        pytest.skip(results[0]["skip"])
    assert results[0]["sharded"] == ["FSDPBlock", "FSDPBlock", "FSDPMLP"]
    assert_grads_match(results)
    assert_grads_match(results, "grads_bf16", atol=bf16_atol)
    assert results[0]["grads_bf16"] != results[0]["grads"]  # the bf16 policy took effect


def test_ddp_two_processes_cpu(tmp_path):
    check_ddp(run_ranks("ddp", "cpu", tmp_path), "gloo")


def test_fsdp_two_processes_cpu(tmp_path):
    check_fsdp(run_ranks("fsdp", "cpu", tmp_path), bf16_atol=2e-2)


def _two_gpus() -> None:
    if torch.cuda.device_count() < 2:
        pytest.skip("needs 2 CUDA GPUs")


@pytest.mark.gpu
def test_setup_cuda_single_process(single_process):
    one = dist.setup("cuda")
    assert one.device == torch.device("cuda", 0) and one.backend is None
    model = dist.wrap_model(nn.Linear(3, 2), one)
    assert next(model.parameters()).device == one.device
    assert dist.broadcast_json([1, "x"], one) == [1, "x"]


@pytest.mark.gpu
def test_ddp_two_processes_nccl(tmp_path):
    _two_gpus()
    check_ddp(run_ranks("ddp", "cuda", tmp_path), "nccl")


@pytest.mark.gpu
def test_fsdp_two_processes_nccl(tmp_path):
    _two_gpus()
    check_fsdp(run_ranks("fsdp", "cuda", tmp_path), bf16_atol=2e-2)
