"""An Exp's training task: assemble a run from the Exp (data, tokenizer, policy, optimizer, checkpoints) and
hand it to the training machinery (:mod:`dexvla.train`: the loop, processes, checkpoints), which knows no Exp.

Stages in order: process setup -> dataset + norm stats -> tokenizer -> policy -> data pipeline +
processor + loader -> optimizer + schedule (+ EMA) -> resume -> :func:`dexvla.train.loop.train_loop`.
Rank 0 computes what every rank needs (norm stats, the tiny tokenizer, a FAST policy's action vocabulary) and
writes it to the output folder first; the other ranks read it from there.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from ..data.stats import NORM_STATS_FILE, NormStats
from ..models.fast import FAST_FILE, FastTokenizer, fit_on_dataset
from ..models.tokenizer import load_tokenizer
from ..policies.base import VLAPolicy
from ..policies.registry import policy_for_config
from ..policies.types import DatasetInfo
from ..train import checkpoint as ckpt
from ..train import dist
from ..train.compile import compile_blocks, wants_compile
from ..train.loop import METRICS_FILE, LoopState, ResumableSampler, cut_metrics, train_loop
from ..train.optim import EMA, make_optimizer, make_scheduler

if TYPE_CHECKING:  # the Exp's type only (it imports this module)
    from .base import BaseExp

log = logging.getLogger("dexvla.train")
TOKENIZER_DIR = "tokenizer"


def fsdp_units(policy: VLAPolicy) -> tuple[type, ...]:
    """The layer classes FSDP shards one by one: the LLM's and vision tower's layers, the head's blocks."""
    return tuple({type(block) for block in policy.blocks()})


def _shared_setup(exp: BaseExp, info: dist.DistInfo) -> tuple[Any, NormStats, Any, DatasetInfo]:
    """(reader, norm stats, tokenizer, dataset info), computed on rank 0 and read by the others."""
    out = exp.output_dir
    reader = exp.open_dataset()
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        stats = exp.norm_stats(reader)
        if not (out / NORM_STATS_FILE).exists():
            stats.save(out / NORM_STATS_FILE)
        tok_dir = out / TOKENIZER_DIR
        if not (tok_dir / "tokenizer_config.json").exists():
            exp.build_tokenizer(reader).save_pretrained(str(tok_dir))
        fit_fast_tokens(exp, reader, stats, tok_dir)
    dist.barrier(info)
    stats = NormStats.load(out / NORM_STATS_FILE)
    tokenizer = load_tokenizer(out / TOKENIZER_DIR)
    return reader, stats, tokenizer, DatasetInfo.of(reader, exp.image_keys(reader))


def fit_fast_tokens(exp: BaseExp, reader: Any, stats: NormStats, folder: Path) -> None:
    """For a policy that reads FAST action tokens: fit their vocabulary on the dataset's chunks as the policy sees
    them (the Exp's pipeline) into ``folder/fast_tokenizer.json``, unless one fitted with the same settings is there."""
    cfg = policy_for_config(exp.model).fast_settings(exp.model)
    if cfg is None:
        return
    if (folder / FAST_FILE).exists() and FastTokenizer.load(folder).fitted_as(cfg, exp.model.horizon):
        return
    pipeline = exp.build_pipeline(stats, DatasetInfo.of(reader, exp.image_keys(reader)))
    fit_on_dataset(reader, pipeline, cfg, seed=exp.trainer.seed).save(folder)


def run_training(exp: BaseExp, resume: bool = False) -> Path:
    """Train ``exp``; returns the final checkpoint folder."""
    info = dist.setup(exp.trainer.device)
    dist.seed_everything(exp.trainer.seed, info)
    out = exp.output_dir
    resume_from = ckpt.latest_checkpoint(out) if resume else None
    if resume and resume_from is None:
        raise FileNotFoundError(f"--resume: no checkpoint under {out} (train without --resume to start fresh, or set "
                                "trainer.output_dir to the run to continue)")
    reader, stats, tokenizer, dinfo = _shared_setup(exp, info)

    torch.manual_seed(exp.trainer.seed)  # the same initial weights on every rank
    policy = exp.build_policy(tokenizer).to(info.device)
    arch = policy.vlm.architecture()
    pipeline = exp.build_pipeline(stats, dinfo)
    processor = exp.build_processor(tokenizer, policy, list(dinfo.cameras.values()))
    dataset = exp.build_dataset(reader, pipeline, processor, dinfo)
    sampler = ResumableSampler(exp.build_sampler(reader, info))
    loader = exp.build_loader(dataset, sampler, processor)

    optimizer = make_optimizer(policy, exp.optimizer)
    scheduler = make_scheduler(optimizer, exp.optimizer, exp.trainer.max_steps)
    ema = EMA(policy, exp.trainer.ema_decay) if exp.trainer.ema_decay > 0 else None
    state = LoopState()
    if resume_from is not None:
        ckpt.load_model_weights(resume_from, policy)
        has_opt = ckpt.has_optimizer_state(resume_from)
        if not has_opt:
            log.warning("%s holds no optimizer state: resuming with fresh optimizer moments (the run will not "
                        "match an uninterrupted one)", resume_from)
        restored = ckpt.load_trainer_state(resume_from, optimizer=optimizer if has_opt else None, scheduler=scheduler)
        state = LoopState(**{k: restored[k] for k in LoopState().to_json()})
        if ema is not None and "ema" in restored:
            ema.load(restored["ema"])
        dist.log(f"resumed from {resume_from} at step {state.step}")
    if resume and info.is_main:  # the steps after the checkpoint run again: their old lines go
        dropped = cut_metrics(out / METRICS_FILE, state.step)
        if dropped:
            dist.log(f"{METRICS_FILE}: dropped {dropped} line(s) logged after step {state.step}")
    if wants_compile(exp.trainer.compile, info.device, sharded=exp.trainer.strategy == "fsdp" and info.distributed):
        dist.log(f"compiling {compile_blocks(policy)} blocks (trainer.compile={exp.trainer.compile}; the first "
                 "steps are slow)")
    model = dist.wrap_model(policy, info, strategy=exp.trainer.strategy, fsdp_modules=fsdp_units(policy),
                            mixed_precision=torch.bfloat16 if info.device.type == "cuda" else None)

    # FSDP shards the optimizer state across ranks; checkpoints then keep weights, schedule, RNG and data
    # position, and a resumed run restarts the AdamW moments.
    sharded = exp.trainer.strategy == "fsdp" and info.distributed
    if sharded:
        dist.log("fsdp: checkpoints hold full weights but not the sharded optimizer state")
    exp_json, model_json = exp.checkpoint_json(dinfo, arch)

    def save(st: LoopState) -> Path:
        weights = full_state_dict(model, policy, info)
        path = out / ckpt.checkpoint_name(st.step)
        if info.is_main:
            path = ckpt.save_checkpoint(
                out, st.step, model=policy if weights is None else weights, model_config=model_json,
                exp_config=exp_json,
                tokenizer=tokenizer, norm_stats=out / NORM_STATS_FILE, optimizer=None if sharded else optimizer,
                scheduler=scheduler,
                ema_state=ema.state_dict(policy) if ema is not None else None, state=st.to_json(),
                save_total_limit=exp.trainer.save_total_limit or None)
        return path

    n_params = sum(p.numel() for p in policy.parameters())
    n_train = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    dist.log(f"{model_json['policy']}: {n_params / 1e6:.1f}M parameters ({n_train / 1e6:.1f}M trained), "
             f"{len(reader)} frames, {info.world_size} process(es) on {info.device}")
    try:
        state = train_loop(model, policy, loader, sampler, optimizer, scheduler, exp.trainer, info, out, save, state,
                           ema=ema, callbacks=exp.callbacks())
    finally:
        reader.close()  # (the loop stops the loader's workers)
    final = out / ckpt.checkpoint_name(state.step)
    dist.barrier(info)
    return final


def full_state_dict(model: torch.nn.Module, policy: VLAPolicy, info: dist.DistInfo) -> dict[str, torch.Tensor] | None:
    """The whole model's weights on rank 0 (gathered from FSDP shards; None means: read the policy)."""
    if not info.distributed or isinstance(model, torch.nn.parallel.DistributedDataParallel) or model is policy:
        return None
    # FSDP runs only: torch.distributed.checkpoint costs ~0.7 s to import, which no other run needs
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    return get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
