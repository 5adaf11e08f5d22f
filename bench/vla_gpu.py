"""GPU figures of issue #4, in one run: CogACT training throughput and MFU (0.5B Qwen2.5-class LLM, SigLIP-base
tower, DiT-B head, 224 px, bf16), and inference latency per action chunk for CogACT (10 DDIM steps with CFG)
and pi0 (10 Euler steps over the cached prefix), eager and as one CUDA graph.

    python bench/vla_gpu.py --out results.json [--batch 32 64 128] [--steps 20] [--compile none blocks]

The training step is the loop's own (:func:`dexvla.train.loop.train_step`: autocast forward, backward,
clipping, fused AdamW), eager and with every block compiled (``trainer.compile``, on by default on CUDA).

Models are random inits of the published shapes (no weights are downloaded); speed does not depend on the
values. FLOPs per training step are counted by torch's FlopCounterMode over a real step (forward + backward:
matmuls and attention), MFU = FLOPs / step time / the GPU's dense bf16 peak. Prints each figure's ratio to
the issue's goal (MFU >= 35%, CogACT latency <= 25 ms).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dexvla.models.tokenizer import train_tiny_tokenizer
from dexvla.models.vlm import VLMConfig
from dexvla.policies.registry import build_policy, policy_for_config
from dexvla.policies.cogact import CogACTConfig
from dexvla.policies.graphed import GraphedPredict
from dexvla.policies.pi0 import Pi0Config
from dexvla.policies.processor import Processor
from dexvla.train.compile import compile_blocks
from dexvla.train.optim import make_optimizer
from dexvla.config import OptimizerConfig, TrainerConfig
from dexvla.train.dist import DistInfo
from dexvla.train.loop import train_step

PEAK_BF16 = {"H100": 989e12, "H200": 989e12, "A100": 312e12}
VLM = VLMConfig(llm="qwen2.5-0.5b", vision="siglip-base", image_size=224)
TINY_VLM = VLMConfig(image_size=224)  # --tiny: check the script itself on a CPU
DEV = "cuda" if torch.cuda.is_available() else "cpu"
PROFILE = False
FLOP_BATCH = 16
PROMPTS = ["pick up the red cube and put it in the basket", "stack the green cube on the blue cube",
           "press the buttons in order: red, green, blue", "put the fruits in the basket"]


def peak_flops() -> float:
    if DEV == "cpu":
        return float("nan")
    name = torch.cuda.get_device_name()
    for key, val in PEAK_BF16.items():
        if key in name:
            return val
    return float("nan")


def make(cfg, tok):  # noqa: ANN001, ANN201
    cls = policy_for_config(cfg)
    tok = cls.prepare_tokenizer(tok, cfg)
    torch.manual_seed(0)
    policy = build_policy(cfg, tok)
    proc = Processor(tok, ["main"], policy.vlm.tokens_per_image, cfg.vlm.image_size)
    return policy, proc


def batch_of(proc: Processor, cfg, n: int, seed: int = 0, pad_to: int | None = None) -> dict:  # noqa: ANN001
    rng = np.random.default_rng(seed)
    samples = [proc({"images": {"main": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)},
                     "prompt": PROMPTS[i % len(PROMPTS)],
                     "state": rng.uniform(-1, 1, cfg.action_dim).astype(np.float32),
                     "actions": rng.uniform(-1, 1, (cfg.horizon, cfg.action_dim)).astype(np.float32),
                     "action_is_pad": np.zeros(cfg.horizon, dtype=bool),
                     "action_dim_mask": np.arange(cfg.action_dim) < 7}) for i in range(n)]
    b = proc.collate(samples, pad_to=pad_to)
    return {k: v.to(DEV) if isinstance(v, torch.Tensor) else v for k, v in b.items()}


def cuda_time(fn, reps: int) -> list[float]:  # noqa: ANN001
    out = []
    sync = torch.cuda.synchronize if DEV == "cuda" else (lambda: None)
    for _ in range(reps):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        out.append(time.perf_counter() - t0)
    return out


@contextlib.contextmanager
def expanded_kv() -> Iterator[None]:
    """Grouped-query attention with its keys/values repeated per head (the counter's SDPA formula wants equal
    head counts; the FLOPs are the same)."""
    import transformers.integrations.sdpa_attention as sdpa

    use_gqa = sdpa.use_gqa_in_sdpa
    sdpa.use_gqa_in_sdpa = lambda *a, **k: False
    try:
        yield
    finally:
        sdpa.use_gqa_in_sdpa = use_gqa


def kernel_kind(name: str) -> str:
    n = name.lower()
    for kind, keys in (("gemm", ("gemm", "sm90_xmma", "cutlass", "nvjet", "cublas")),
                       ("attention", ("flash", "fmha", "attention", "efficient")),
                       ("optimizer", ("adam", "foreach", "multi_tensor")),
                       ("triton (fused)", ("triton",)), ("reduce / norm", ("reduce", "norm", "softmax")),
                       ("copy / cast", ("copy", "cast", "convert")), ("elementwise", ("elementwise", "vectorized"))):
        if any(k in n for k in keys):
            return kind
    return "other"


def profile_step(step, label: str) -> None:  # noqa: ANN001
    """GPU busy time by kernel kind over 3 steps, the top kernels, and the wall time of those steps."""
    from torch.profiler import ProfilerActivity, profile

    torch.cuda.synchronize()
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(3):
            step()
        torch.cuda.synchronize()
    wall = (time.perf_counter() - t0) / 3 * 1e3
    kinds: dict[str, float] = {}
    for e in prof.key_averages():  # GPU time per step by kind (CPU-side events have none)
        kind = kernel_kind(e.key)
        kinds[kind] = kinds.get(kind, 0.0) + getattr(e, "self_device_time_total", 0.0) / 3e3
    busy = sum(kinds.values())
    print(f"profile {label}: wall {wall:.0f} ms/step (profiled), GPU busy {busy:.0f} ms/step; "
          + ", ".join(f"{k} {v:.1f}" for k, v in sorted(kinds.items(), key=lambda kv: -kv[1])), flush=True)
    print(prof.key_averages().table(sort_by="self_cuda_time_total", row_limit=40, max_name_column_width=90),
          flush=True)


def train_speed(vlm: VLMConfig, batch_size: int, steps: int, tok, compile_mode: str = "none") -> dict:  # noqa: ANN001
    cfg = CogACTConfig(vlm=vlm, dit_size="B", horizon=16)
    policy, proc = make(cfg, tok)
    policy.to(DEV).train()
    opt = make_optimizer(policy, OptimizerConfig(lr=1e-5))
    batch = batch_of(proc, cfg, batch_size)

    info = DistInfo(rank=0, local_rank=0, world_size=1, device=torch.device(DEV), backend=None)
    trainer = TrainerConfig(precision="auto", max_grad_norm=1.0)

    def step() -> None:  # what the training loop runs for one optimizer step
        train_step(policy, policy, [batch], opt, trainer, info)

    from torch.utils.flop_counter import FlopCounterMode

    # FLOPs are linear in the batch: counted eagerly on a slice of it (the compiled step does the same matmuls;
    # an eager step of the whole batch would need more memory than the compiled one)
    small = {k: v[:FLOP_BATCH] if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    counter = FlopCounterMode(display=False)
    with counter, expanded_kv():
        train_step(policy, policy, [small], opt, trainer, info)
    flops = counter.get_total_flops() * batch_size / min(batch_size, FLOP_BATCH)
    if compile_mode == "blocks":
        compile_blocks(policy)
    if DEV == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for _ in range(3):
        step()
    warmup_s = time.perf_counter() - t0
    if PROFILE:
        profile_step(step, f"batch {batch_size}, compile {compile_mode}")
    times = cuda_time(step, steps)
    t = statistics.median(times)
    mem = torch.cuda.max_memory_allocated() / 2**30 if DEV == "cuda" else float("nan")
    params = sum(p.numel() for p in policy.parameters())
    mfu = flops / t / peak_flops()
    return {"batch": batch_size, "seq_len": int(batch["input_ids"].shape[1]), "params_M": params / 1e6,
            "step_ms": 1000 * t, "samples_per_s": batch_size / t, "tflops_per_step": flops / 1e12,
            "achieved_tflops": flops / t / 1e12, "mfu": mfu, "max_mem_GiB": mem, "compile": compile_mode,
            "warmup_s": warmup_s}


def latency(cfg, tok, reps: int) -> dict:  # noqa: ANN001
    policy, proc = make(cfg, tok)
    policy.to(DEV, torch.bfloat16).eval()
    batch = batch_of(proc, cfg, 1, pad_to=proc.max_length)
    g = torch.Generator(device=DEV).manual_seed(0)
    eager = cuda_time(lambda: policy.predict(batch, generator=g), reps)
    if DEV == "cpu":
        return {"policy": policy.name, "eager_ms": 1000 * statistics.median(eager[1:])}
    graphed = GraphedPredict(policy, batch)
    replay = cuda_time(lambda: graphed(batch, generator=g), reps)
    noise = torch.randn((1, cfg.horizon, cfg.action_dim), device=DEV)
    policy.static_masks = True
    a = policy.predict(batch, noise=noise)
    graphed.noise.copy_(noise)
    graphed.graph.replay()
    diff = float((graphed.out.float() - a.float()).abs().max())
    out = {"policy": policy.name, "horizon": cfg.horizon, "seq_len": int(batch["input_ids"].shape[1]),
           "eager_ms": 1000 * statistics.median(eager[5:]), "graph_ms": 1000 * statistics.median(replay[5:]),
           "graph_vs_eager_max_abs_diff": diff}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="vla_gpu.json")
    ap.add_argument("--batch", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--compile", nargs="+", default=["none", "blocks"], choices=["none", "blocks"],
                    help="how to run the training step: eager (none) and/or each block compiled (blocks, what "
                         "trainer.compile=auto does on CUDA)")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--skip-latency", action="store_true")
    ap.add_argument("--profile", action="store_true", help="print the training step's top CUDA kernels")
    ap.add_argument("--tiny", action="store_true", help="tiny presets (a CPU check of this script)")
    args = ap.parse_args()
    global PROFILE
    PROFILE = args.profile
    vlm = TINY_VLM if args.tiny else VLM
    torch.backends.cuda.matmul.allow_tf32 = True
    import transformers

    res: dict = {"gpu": torch.cuda.get_device_name() if DEV == "cuda" else "cpu", "torch": torch.__version__,
                 "transformers": transformers.__version__, "peak_bf16_tflops": peak_flops() / 1e12,
                 "train": [], "latency": []}
    tok = train_tiny_tokenizer(PROMPTS, vocab_size=1024)

    def dump() -> None:
        Path(args.out).write_text(json.dumps(res, indent=2))

    for cfg in () if args.skip_latency else (CogACTConfig(vlm=vlm, dit_size="B", horizon=16),
                                             Pi0Config(vlm=vlm, horizon=50)):
        r = latency(cfg, tok, args.reps)
        res["latency"].append(r)
        if DEV == "cuda":
            torch.cuda.empty_cache()
        if DEV == "cpu":
            print(r)
            continue
        print(f"latency {r['policy']}: eager {r['eager_ms']:.1f} ms, CUDA graph {r['graph_ms']:.1f} ms "
              f"(goal 25 ms: {25 / r['graph_ms']:.2f}x), max diff {r['graph_vs_eager_max_abs_diff']:.2e}", flush=True)
        dump()
    if not args.skip_train:
        for b in args.batch:
            for comp in args.compile:
                if DEV == "cuda":
                    torch.cuda.empty_cache()
                r = train_speed(vlm, b, args.steps, tok, comp)
                res["train"].append(r)
                print(f"train cogact-0.5B batch {b}, compile {comp}: {r['step_ms']:.0f} ms/step, "
                      f"{r['samples_per_s']:.0f} samples/s, {r['achieved_tflops']:.0f} TFLOP/s, "
                      f"MFU {100 * r['mfu']:.1f}% "
                      f"(goal 35%: {r['mfu'] / 0.35:.2f}x), {r['max_mem_GiB']:.1f} GiB", flush=True)
                dump()
    dump()


if __name__ == "__main__":
    main()
