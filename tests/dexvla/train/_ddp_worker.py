"""One rank of a multi-process test of dexvla.train.dist, started by test_dist.py.

Usage: ``python _ddp_worker.py {ddp|fsdp} {cpu|cuda} OUT_DIR`` with RANK, LOCAL_RANK, WORLD_SIZE, MASTER_ADDR and
MASTER_PORT set. Each rank computes the loss of a small seeded MLP on its slice of a fixed batch, back-propagates
through the wrapped model and writes its gradients (and the results of the other collectives) to
``OUT_DIR/rank{RANK}.json``. In fsdp mode a rank whose backend lacks FSDP2's collectives writes ``{"skip": why}``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
import torch.distributed as tdist
from torch import nn

BATCH = 8


class Block(nn.Module):
    """A residual MLP block: the unit FSDP shards on its own."""

    def __init__(self, dim: int):
        super().__init__()
        self.fc = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + torch.tanh(self.fc(x))


class MLP(nn.Module):
    def __init__(self, dim_in: int = 4, dim: int = 16, dim_out: int = 2, depth: int = 2):
        super().__init__()
        self.inp = nn.Linear(dim_in, dim)
        self.blocks = nn.Sequential(*[Block(dim) for _ in range(depth)])
        self.out = nn.Linear(dim, dim_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.blocks(self.inp(x)))


def build_model() -> MLP:
    torch.manual_seed(0)
    return MLP()


def batch() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return torch.randn(BATCH, 4, generator=g), torch.randn(BATCH, 2, generator=g)


def loss_fn(model: nn.Module, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return nn.functional.mse_loss(model(x), y)


def reference_grads() -> dict[str, list]:
    """Single-process gradients of the mean loss over the full batch."""
    model = build_model()
    x, y = batch()
    loss_fn(model, x, y).backward()
    return {name: p.grad.tolist() for name, p in model.named_parameters()}


def _full(t: torch.Tensor) -> torch.Tensor:
    return t.full_tensor() if hasattr(t, "full_tensor") else t  # FSDP2 keeps sharded DTensors


def local_grads(model: nn.Module, info) -> dict[str, list]:
    from dexvla.train import dist

    x, y = batch()
    per_rank = BATCH // info.world_size
    sl = slice(info.rank * per_rank, (info.rank + 1) * per_rank)
    loss_fn(model, x[sl].to(info.device), y[sl].to(info.device)).backward()
    return {name: _full(p.grad).float().cpu().tolist() for name, p in dist.unwrap(model).named_parameters()}


def fsdp_collectives_missing(info) -> str | None:
    """Why this backend can't run FSDP2 (it needs all_gather_into_tensor and reduce_scatter_tensor), or None."""
    # newer torch renames them *_single (and deprecates the old names); FSDP2 calls whichever its torch has
    all_gather = getattr(tdist, "all_gather_single", None) or tdist.all_gather_into_tensor
    reduce_scatter = getattr(tdist, "reduce_scatter_single", None) or tdist.reduce_scatter_tensor
    t = torch.ones(2 * info.world_size, device=info.device)
    try:
        all_gather(torch.empty_like(t).repeat(info.world_size), t)
        reduce_scatter(torch.empty(2, device=info.device), t)
    except (RuntimeError, NotImplementedError, ValueError) as e:
        return f"backend {info.backend} lacks FSDP2 collectives: {type(e).__name__}: {str(e).splitlines()[0]}"
    return None


def main(mode: str, device: str, out_dir: Path) -> None:
    torch.set_num_threads(1)
    from dexvla.train import dist

    info = dist.setup(device)
    assert dist.setup(device) is info
    out: dict = {"rank": info.rank, "world_size": info.world_size, "backend": info.backend,
                 "device": str(info.device)}
    if mode == "ddp":
        wrapped = dist.wrap_model(build_model(), info, "ddp")
        out["wrapper"] = type(wrapped).__name__
        out["unwrapped"] = type(dist.unwrap(wrapped)).__name__
        out["grads"] = local_grads(wrapped, info)
        out["mean"] = dist.all_reduce_mean({"b": 2.0 * info.rank + 1.0, "a": float(info.rank)}, info)
        payload = {"rank": info.rank, "items": [1, 2.5, None], "text": "héllo"}
        out["from0"] = dist.broadcast_json(payload if info.rank == 0 else None, info)
        out["from1"] = dist.broadcast_json(payload if info.rank == 1 else None, info, src=1)
        out["shard"] = dist.shard_indices(11, info, seed=3, epoch=2, drop_last=False)
        dist.seed_everything(5, info)
        out["rand"] = torch.rand(3).tolist()
        dist.barrier(info)
    elif mode == "fsdp":
        why = fsdp_collectives_missing(info)
        if why is not None:
            out["skip"] = why
        else:
            model = dist.wrap_model(build_model(), info, "fsdp", fsdp_modules=(Block,))
            out["sharded"] = sorted(type(m).__name__ for m in model.modules() if type(m).__name__.startswith("FSDP"))
            out["grads"] = local_grads(model, info)
            mp_model = dist.wrap_model(build_model(), info, "fsdp", fsdp_modules=(Block,),
                                       mixed_precision=torch.bfloat16)
            out["grads_bf16"] = local_grads(mp_model, info)
    else:
        raise SystemExit(f"unknown mode {mode!r}")
    (out_dir / f"rank{info.rank}.json").write_text(json.dumps(out))
    dist.teardown()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], Path(sys.argv[3]))
