"""Running one training script on 1..N processes.

The same script works both ways:

* ``python train.py``: one process, no process group, ``world_size == 1``;
* ``torchrun --nproc_per_node=N train.py``: N processes; torchrun sets ``RANK``, ``LOCAL_RANK``,
  ``WORLD_SIZE``, ``MASTER_ADDR`` and ``MASTER_PORT``, and :func:`setup` joins the process group.

Typical use::

    info = dist.setup()                      # DistInfo(rank, local_rank, world_size, device, backend)
    dist.seed_everything(cfg.seed, info)
    model = dist.wrap_model(policy, info, "ddp")
    sampler = dist.ShardedSampler(len(dataset), info, seed=cfg.seed)
    for epoch in range(epochs):
        sampler.set_epoch(epoch)
        ...
        logs = dist.all_reduce_mean({"loss": loss.item()}, info)
        dist.log(f"epoch {epoch} loss {logs['loss']:.4f}")
    dist.teardown()

Every collective here (:func:`all_reduce_mean`, :func:`barrier`, :func:`broadcast_json`) must be called by all
ranks, in the same order; on one process each is a no-op (or the identity). Nothing here knows about any model.
"""

from __future__ import annotations

import functools
import json
import math
import os
import random
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
import torch.distributed as tdist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from ..config import STRATEGIES

__all__ = [
    "DistInfo",
    "setup",
    "teardown",
    "wrap_model",
    "unwrap",
    "all_reduce_mean",
    "barrier",
    "broadcast_json",
    "shard_indices",
    "ShardedSampler",
    "GroupedShardedSampler",
    "seed_everything",
    "rank_zero_only",
    "log",
]

DEVICES = ("auto", "cpu", "cuda")

_F = TypeVar("_F", bound=Callable[..., Any])


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in the run.

    Attributes:
        rank: global rank, 0..world_size-1.
        local_rank: rank on this host (picks the CUDA device).
        world_size: number of processes.
        device: the device this process trains on.
        backend: the process group's backend ("nccl" or "gloo"), or None on one process.
    """

    rank: int
    local_rank: int
    world_size: int
    device: torch.device
    backend: str | None

    @property
    def is_main(self) -> bool:
        """True on rank 0 (the process that logs, saves checkpoints, ...)."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """True when more than one process takes part."""
        return self.world_size > 1


_INFO: DistInfo | None = None  # set by setup(), cleared by teardown()
_CREATED_GROUP = False  # whether setup() initialized the default process group


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r} is not an integer") from None


def setup(device: str = "auto") -> DistInfo:
    """Read the launcher's environment, join the process group when there are several processes.

    Args:
        device: "auto" (``cuda:LOCAL_RANK`` when CUDA is available, else CPU), "cpu" (forces CPU and, with
            several processes, the gloo backend) or "cuda" (requires CUDA).

    Returns:
        The run's :class:`DistInfo`. Idempotent: later calls return the first call's info (whatever ``device``
        they pass) until :func:`teardown`.

    Raises:
        ValueError: for an unknown ``device`` or a malformed environment.
        RuntimeError: for "cuda" without CUDA, or a LOCAL_RANK beyond this host's GPUs.
    """
    global _INFO, _CREATED_GROUP
    if _INFO is not None:
        return _INFO
    if device not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {device!r}")

    world_size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", rank)  # torchrun always sets it; a bare RANK means one host
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"bad environment: RANK={rank}, WORLD_SIZE={world_size}")

    cuda = torch.cuda.is_available()
    if device == "cuda" and not cuda:
        raise RuntimeError("setup(device='cuda'): CUDA is not available (this torch build or host has no GPU)")
    use_cuda = cuda and device != "cpu"
    if use_cuda:
        if local_rank >= torch.cuda.device_count():
            raise RuntimeError(f"LOCAL_RANK={local_rank} but this host has {torch.cuda.device_count()} CUDA devices")
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
    else:
        dev = torch.device("cpu")

    backend = None
    if world_size > 1:
        backend = "nccl" if use_cuda else "gloo"
        if tdist.is_initialized():  # a launcher or test harness already joined; use its group
            backend = tdist.get_backend()
        else:
            kwargs: dict[str, Any] = {"device_id": dev} if backend == "nccl" else {}
            tdist.init_process_group(backend=backend, rank=rank, world_size=world_size, **kwargs)
            _CREATED_GROUP = True
    _INFO = DistInfo(rank=rank, local_rank=local_rank, world_size=world_size, device=dev, backend=backend)
    return _INFO


def teardown() -> None:
    """Destroy the process group if :func:`setup` created it, and forget the cached info."""
    global _INFO, _CREATED_GROUP
    if _CREATED_GROUP and tdist.is_initialized():
        tdist.destroy_process_group()
    _INFO = None
    _CREATED_GROUP = False


def _fsdp_api() -> tuple[Callable[..., Any], type]:
    """``fully_shard`` and ``MixedPrecisionPolicy`` from wherever this torch keeps them (imported here, when FSDP is
    asked for: torch.distributed.fsdp costs ~0.6 s to import, and its home depends on the torch version)."""
    try:
        from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard
    except ImportError:  # torch < 2.6 has FSDP2 under its composable API only
        from torch.distributed._composable.fsdp import MixedPrecisionPolicy, fully_shard
    return fully_shard, MixedPrecisionPolicy


def wrap_model(
    model: nn.Module,
    info: DistInfo,
    strategy: str = "ddp",
    fsdp_modules: tuple[type[nn.Module], ...] | None = None,
    mixed_precision: torch.dtype | None = None,
    find_unused_parameters: bool = False,
) -> nn.Module:
    """Move ``model`` to ``info.device`` and wrap it for data-parallel training.

    Args:
        model: the module to train.
        info: from :func:`setup`.
        strategy: "ddp" (``DistributedDataParallel``: full replica per rank, gradients averaged in backward) or
            "fsdp" (FSDP2 ``fully_shard``: parameters, gradients and optimizer state sharded across ranks).
        fsdp_modules: for "fsdp", module classes (e.g. decoder-layer classes) each instance of which is sharded
            as its own unit, before the root; without them the whole model is one unit.
        mixed_precision: for "fsdp", the dtype parameters are all-gathered and computed in (gradients are
            reduced in float32). Ignored by "ddp" and on one process: use ``torch.autocast`` there.
        find_unused_parameters: for "ddp", allow parameters that get no gradient in a step.

    Returns:
        On one process, ``model`` itself (moved); with "ddp", a ``DistributedDataParallel``; with "fsdp", ``model``
        itself, sharded in place (FSDP2 swaps its class). Build the optimizer from the returned module's
        parameters *after* wrapping.

    Raises:
        ValueError: for an unknown strategy.
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; expected one of {STRATEGIES}")
    model = model.to(info.device)
    if not info.distributed:
        return model
    if strategy == "ddp":
        device_ids = [info.device.index] if info.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=device_ids, find_unused_parameters=find_unused_parameters)

    from torch.distributed.device_mesh import init_device_mesh  # FSDP only, like _fsdp_api's imports

    fully_shard, MixedPrecisionPolicy = _fsdp_api()
    kwargs: dict[str, Any] = {"mesh": init_device_mesh(info.device.type, (info.world_size,))}
    if mixed_precision is not None:
        kwargs["mp_policy"] = MixedPrecisionPolicy(param_dtype=mixed_precision, reduce_dtype=torch.float32)
    if fsdp_modules:
        # innermost first, so that a unit nested in another unit is sharded before its parent
        units = [m for m in model.modules() if m is not model and isinstance(m, fsdp_modules)]
        for module in reversed(units):
            fully_shard(module, **kwargs)
    fully_shard(model, **kwargs)
    return model


def unwrap(model: nn.Module) -> nn.Module:
    """The module under a ``DistributedDataParallel`` wrapper (its ``.module``); any other model as it is."""
    while isinstance(model, DistributedDataParallel):
        model = model.module
    return model


def all_reduce_mean(values: dict[str, float], info: DistInfo) -> dict[str, float]:
    """Average scalar metrics over ranks with one all-reduce.

    Every rank must pass the same keys (in any order). On one process the values come back unchanged (as floats).
    """
    if not info.distributed or not values:
        return {k: float(v) for k, v in values.items()}
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=info.device)
    tdist.all_reduce(t, op=tdist.ReduceOp.SUM)
    mean = (t / info.world_size).tolist()
    by_key = dict(zip(keys, mean))
    return {k: by_key[k] for k in values}


def barrier(info: DistInfo) -> None:
    """Wait until every rank gets here (no-op on one process)."""
    if not info.distributed:
        return
    if info.backend == "nccl":
        tdist.barrier(device_ids=[info.device.index])
    else:
        tdist.barrier()


def broadcast_json(obj: Any, info: DistInfo, src: int = 0) -> Any:
    """Send a JSON-serializable object from rank ``src`` to every rank (without pickle).

    ``src`` serializes ``obj`` with ``json`` into a uint8 tensor; its length is broadcast first, then its bytes.
    Other ranks' ``obj`` is ignored (pass None). Every rank, ``src`` included, returns the decoded object, so all
    of them see the same JSON types (tuples become lists, dict keys strings). On one process: a JSON round trip.
    """
    if not info.distributed:
        return json.loads(json.dumps(obj))
    if info.rank == src:
        payload = json.dumps(obj).encode("utf-8")
        length = torch.tensor([len(payload)], dtype=torch.int64, device=info.device)
    else:
        payload = b""
        length = torch.zeros(1, dtype=torch.int64, device=info.device)
    tdist.broadcast(length, src=src)
    if info.rank == src:
        data = torch.frombuffer(bytearray(payload), dtype=torch.uint8).to(info.device)
    else:
        data = torch.empty(int(length.item()), dtype=torch.uint8, device=info.device)
    tdist.broadcast(data, src=src)
    return json.loads(data.cpu().numpy().tobytes().decode("utf-8"))


def shard_indices(
    n: int, info: DistInfo, seed: int, epoch: int, shuffle: bool = True, drop_last: bool = True
) -> list[int]:
    """This rank's share of ``range(n)`` for one epoch.

    All ranks draw the same permutation (``torch.Generator`` seeded with ``seed + epoch``; identity without
    ``shuffle``) and rank r takes positions ``r, r + world_size, ...``. Every rank gets the same number of
    indices, so every rank runs the same number of steps:

    * ``drop_last=True``: the permutation is cut to ``(n // world_size) * world_size`` entries (the rest are
      skipped this epoch; a different rest every epoch when shuffling);
    * ``drop_last=False``: it is padded to ``ceil(n / world_size) * world_size`` entries by repeating its own
      start (cyclically when ``n < world_size``), so the union covers ``range(n)`` and up to ``world_size - 1``
      indices appear twice.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if shuffle:
        g = torch.Generator()
        g.manual_seed(seed + epoch)
        order = torch.randperm(n, generator=g).tolist()
    else:
        order = list(range(n))
    ws = info.world_size
    if drop_last:
        order = order[: (n // ws) * ws]
    elif n > 0:
        total = math.ceil(n / ws) * ws
        order = (order * math.ceil(total / n))[:total]
    return order[info.rank :: ws]


class ShardedSampler(torch.utils.data.Sampler[int]):
    """A ``DataLoader`` sampler yielding :func:`shard_indices` of the current epoch (call :meth:`set_epoch`)."""

    def __init__(self, n: int, info: DistInfo, seed: int = 0, shuffle: bool = True, drop_last: bool = True):
        self.n = n
        self.info = info
        self.seed = seed
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Pick the epoch whose permutation :meth:`__iter__` yields."""
        self.epoch = epoch

    def indices(self) -> list[int]:
        """This rank's indices for the current epoch."""
        return shard_indices(self.n, self.info, self.seed, self.epoch, self.shuffle, self.drop_last)

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices())

    def __len__(self) -> int:
        ws = self.info.world_size
        return self.n // ws if self.drop_last else math.ceil(self.n / ws)


class GroupedShardedSampler(torch.utils.data.Sampler[int]):
    """Shards whole groups of indices (e.g. consecutive frames of one episode) across ranks.

    The groups are sharded like :func:`shard_indices` shards indices (same permutation on every rank, then
    striding, equal numbers of *groups* per rank), and the sampler yields the indices of this rank's groups one
    group after the other, each group in its given order. With a sequential ``DataLoader`` (no shuffling) and a
    batch size equal to the group length, every batch is one group. Groups of unequal lengths give ranks unequal
    numbers of indices: make them equal (or step per group) so that every rank runs the same number of steps.
    """

    def __init__(
        self,
        groups: Sequence[Sequence[int]],
        info: DistInfo,
        seed: int = 0,
        shuffle: bool = True,
        drop_last: bool = True,
    ):
        self.groups = [list(g) for g in groups]
        self.info = info
        self.seed = seed
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Pick the epoch whose permutation :meth:`__iter__` yields."""
        self.epoch = epoch

    def rank_groups(self) -> list[list[int]]:
        """This rank's groups for the current epoch, in the order they are yielded."""
        picked = shard_indices(len(self.groups), self.info, self.seed, self.epoch, self.shuffle, self.drop_last)
        return [self.groups[i] for i in picked]

    def __iter__(self) -> Iterator[int]:
        for group in self.rank_groups():
            yield from group

    def __len__(self) -> int:
        return sum(len(g) for g in self.rank_groups())


def seed_everything(seed: int, info: DistInfo) -> None:
    """Seed python's ``random``, numpy and torch (CPU and every CUDA device) with ``seed + rank``.

    Ranks get different streams (different dropout masks, augmentations); identical initial weights come from
    the wrapper (DDP broadcasts rank 0's) or from seeding before building the model. Deterministic algorithms
    are left as they are.
    """
    s = seed + info.rank
    random.seed(s)
    np.random.seed(s % 2**32)
    torch.manual_seed(s)  # seeds CUDA too
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(s)


def _rank() -> int:
    if _INFO is not None:
        return _INFO.rank
    if tdist.is_available() and tdist.is_initialized():
        return tdist.get_rank()
    return _env_int("RANK", 0)


def rank_zero_only(fn: _F) -> _F:
    """Decorator: run ``fn`` on rank 0 only; other ranks get None. The rank is read at call time."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if _rank() == 0:
            return fn(*args, **kwargs)
        return None

    return wrapper  # type: ignore[return-value]


@rank_zero_only
def log(msg: str) -> None:
    """Print ``msg`` (flushed) on rank 0 only."""
    print(msg, flush=True)
