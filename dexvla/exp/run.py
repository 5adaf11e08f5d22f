"""An Exp's training task: assemble a run from the Exp (data, tokenizer, policy, optimizer, checkpoints) and
hand it to the training machinery (:mod:`dexvla.train`: the loop, processes, checkpoints), which knows no Exp.

Stages in order: process setup -> dataset + norm stats -> tokenizer -> policy -> data pipeline +
processor + loader -> optimizer + schedule (+ EMA) -> resume -> :func:`dexvla.train.loop.train_loop`.
Rank 0 computes what every rank needs (norm stats, the tiny tokenizer, a FAST policy's action vocabulary) and
writes it to the output folder first; the other ranks read it from there. Several datasets (``data.datasets``) each
keep their stats and pipeline (:mod:`dexvla.exp.training_data`); checkpoints copy every dataset's stats file.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from ..data.stats import NORM_STATS_FILE
from ..models.fast import FAST_FILE, FastTokenizer, fit_on_datasets
from ..models.tokenizer import load_tokenizer
from ..policies.base import VLAPolicy, resolve_readout_views
from ..policies.registry import policy_for_config
from ..train import checkpoint as ckpt
from ..train import dist
from ..train.compile import compile_blocks, wants_compile
from ..train.loop import METRICS_FILE, LoopState, ResumableSampler, cut_metrics, train_loop
from ..train.optim import EMA, make_optimizer, make_scheduler
from ..train.sharded import gather_model_state, gather_optimizer_state, is_sharded, load_optimizer_state

from .training_data import TrainingData, build_training_set

if TYPE_CHECKING:  # the Exp's type only (it imports this module)
    from .base import BaseExp

log = logging.getLogger("dexvla.train")
TOKENIZER_DIR = "tokenizer"


def fsdp_units(policy: VLAPolicy) -> tuple[type, ...]:
    """The layer classes FSDP shards one by one: the LLM's and vision tower's layers, the head's blocks."""
    return tuple({type(block) for block in policy.blocks()})


def _shared_setup(exp: BaseExp, info: dist.DistInfo) -> tuple[TrainingData, Any]:
    """(the datasets with their stats and infos, tokenizer), computed on rank 0 and read by the others."""
    out = exp.output_dir
    data = TrainingData.open(exp)
    if info.is_main:
        data.write_stats(exp, out)
        data.load(exp, out)
        tok_dir = out / TOKENIZER_DIR
        if not (tok_dir / "tokenizer_config.json").exists():
            exp.build_tokenizer(data.readers).save_pretrained(str(tok_dir))
        fit_fast_tokens(exp, data, tok_dir)
    dist.barrier(info)
    if not info.is_main:
        data.load(exp, out)
    tokenizer = load_tokenizer(out / TOKENIZER_DIR)
    return data, tokenizer


def fit_fast_tokens(exp: BaseExp, data: TrainingData, folder: Path) -> None:
    """For a policy that reads FAST action tokens: fit their vocabulary on the datasets' chunks as the policy sees
    them (each dataset's pipeline; several datasets share ``fast.fit_chunks`` by weight) into
    ``folder/fast_tokenizer.json``, unless one fitted with the same settings is there."""
    cfg = policy_for_config(exp.model).fast_settings(exp.model)
    if cfg is None:
        return
    if (folder / FAST_FILE).exists() and FastTokenizer.load(folder).fitted_as(cfg, exp.model.horizon):
        return
    pipelines = [exp.build_pipeline(s, d) for s, d in zip(data.stats, data.infos)]
    fit_on_datasets(list(zip(data.readers, pipelines, data.weights)), cfg, seed=exp.trainer.seed).save(folder)


def run_training(exp: BaseExp, resume: bool = False) -> Path:
    """Train ``exp``; returns the final checkpoint folder."""
    info = dist.setup(exp.trainer.device)
    dist.seed_everything(exp.trainer.seed, info)
    out = exp.output_dir
    resume_from = ckpt.latest_checkpoint(out) if resume else None
    if resume and resume_from is None:
        raise FileNotFoundError(f"--resume: no checkpoint under {out} (train without --resume to start fresh, or set "
                                "trainer.output_dir to the run to continue)")
    data, tokenizer = _shared_setup(exp, info)

    resolve_readout_views(exp.model, len(data.infos[0].cameras))
    torch.manual_seed(exp.trainer.seed)  # the same initial weights on every rank
    policy = exp.build_policy(tokenizer).to(info.device)
    arch = policy.vlm.architecture()
    dataset, base_sampler, processor = build_training_set(exp, data, tokenizer, policy, info)
    sampler = ResumableSampler(base_sampler)
    loader = exp.build_loader(dataset, sampler, processor)

    state = LoopState()
    if resume_from is not None:  # the whole weights, before sharding (fully_shard keeps each rank's part)
        ckpt.load_model_weights(resume_from, policy)
    if wants_compile(exp.trainer.compile, info.device, sharded=exp.trainer.strategy == "fsdp" and info.distributed):
        dist.log(f"compiling {compile_blocks(policy)} blocks (trainer.compile={exp.trainer.compile}; the first "
                 "steps are slow)")
    model = dist.wrap_model(policy, info, strategy=exp.trainer.strategy, fsdp_modules=fsdp_units(policy),
                            mixed_precision=torch.bfloat16 if info.device.type == "cuda" else None)
    # after wrapping: FSDP2 replaces the parameters with their shards, which the optimizer and the EMA must hold
    sharded = is_sharded(policy)
    optimizer = make_optimizer(policy, exp.optimizer)
    scheduler = make_scheduler(optimizer, exp.optimizer, exp.trainer.max_steps)
    ema = EMA(policy, exp.trainer.ema_decay) if exp.trainer.ema_decay > 0 else None
    if resume_from is not None:
        has_opt = ckpt.has_optimizer_state(resume_from)
        if not has_opt:
            log.warning("%s holds no optimizer state: resuming with fresh optimizer moments (the run will not "
                        "match an uninterrupted one)", resume_from)
        restored = ckpt.load_trainer_state(
            resume_from, optimizer=optimizer if has_opt else None, scheduler=scheduler,
            load_optimizer=lambda saved: load_optimizer_state(policy, optimizer, saved))
        state = LoopState(**{k: restored[k] for k in LoopState().to_json()})
        if ema is not None and "ema" in restored:
            ema.load(restored["ema"])
        dist.log(f"resumed from {resume_from} at step {state.step}")
    if resume and info.is_main:  # the steps after the checkpoint run again: their old lines go
        dropped = cut_metrics(out / METRICS_FILE, state.step)
        if dropped:
            dist.log(f"{METRICS_FILE}: dropped {dropped} line(s) logged after step {state.step}")
    exp_json, model_json = exp.checkpoint_json(data.infos[0], arch, data.infos)

    def save(st: LoopState) -> Path:
        # an FSDP run gathers the whole weights, optimizer state and averages first: every rank takes part
        weights = gather_model_state(policy) if sharded else policy.state_dict()
        optimizer_state = gather_optimizer_state(policy, optimizer) if sharded else None
        ema_state = ema.state_dict(weights) if ema is not None else None
        path = out / ckpt.checkpoint_name(st.step)
        if info.is_main:
            path = ckpt.save_checkpoint(
                out, st.step, model=weights, model_config=model_json, exp_config=exp_json,
                tokenizer=tokenizer, norm_stats=out / NORM_STATS_FILE, dataset_stats=data.checkpoint_stats(out),
                optimizer=optimizer, optimizer_state=optimizer_state, scheduler=scheduler,
                ema_state=ema_state, state=st.to_json(),
                save_total_limit=exp.trainer.save_total_limit or None)
        return path

    n_params = sum(p.numel() for p in policy.parameters())
    n_train = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    what = f"{data.frames} frames" + (f" of {len(data.readers)} datasets" if data.several else "")
    dist.log(f"{model_json['policy']}: {n_params / 1e6:.1f}M parameters ({n_train / 1e6:.1f}M trained), "
             f"{what}, {info.world_size} process(es) on {info.device}")
    try:
        state = train_loop(model, policy, loader, sampler, optimizer, scheduler, exp.trainer, info, out, save, state,
                           ema=ema, callbacks=exp.callbacks())
    finally:
        data.close()  # (the loop stops the loader's workers)
    final = out / ckpt.checkpoint_name(state.step)
    dist.barrier(info)
    return final
