"""A 0.5B CogACT (Qwen2.5-0.5B-class LLM, SigLIP-base tower, DiT-B, 224 px, bf16, CUDA graphs) behind the
inference service on one GPU (issue #5): requests/s over loopback with 16 concurrent clients, one request
per batch vs dynamic batching, and each one's latency.

    python bench/serve_gpu.py [--clients 16] [--seconds 10] [--max-batch 8] [--out results.json]

The model is a random init of the published shapes (speed does not depend on the values), wrapped in the
same runtime ``Policy`` a checkpoint loads into, so requests run the full inference path (transforms,
processor, model, inverse transforms).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dexvla.data.stats import NormStats
from dexvla.data.transforms import KeyStats
from dexvla.exp.base import DatasetInfo
from dexvla.exp.policies import CogACTExp
from dexvla.models.tokenizer import train_tiny_tokenizer
from dexvla.models.vlm import VLMConfig
from dexvla.policies.registry import build_policy, policy_for_config
from dexvla.policies.cogact import CogACTConfig
from dexvla.policies.runtime import Policy
from dexvla.policies.types import Observation
from dexvla.serve.client import PolicyClient
from dexvla.serve.server import PolicyServer, ServeConfig

D = 7
PROMPT = "pick up the red cube and put it in the basket"


def stats(mode: str, horizon: int) -> NormStats:
    one = KeyStats(min=-np.ones(D), max=np.ones(D), mean=np.zeros(D), std=np.ones(D), q01=-np.ones(D), q99=np.ones(D))
    return NormStats({"state": one, "action": one}, "quantile", mode, horizon, [D - 1], [])


def policy(tiny: bool) -> Policy:
    vlm = VLMConfig(image_size=224) if tiny else VLMConfig(llm="qwen2.5-0.5b", vision="siglip-base", image_size=224)
    exp = CogACTExp()
    exp.model = CogACTConfig(vlm=vlm, dit_size="tiny" if tiny else "B", horizon=16)
    tok = train_tiny_tokenizer([PROMPT], vocab_size=400)
    tok = policy_for_config(exp.model).prepare_tokenizer(tok, exp.model)
    torch.manual_seed(0)
    model = build_policy(exp.model, tok)
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    model.to(dev, dtype=torch.bfloat16 if dev.type == "cuda" else torch.float32)
    info = DatasetInfo(cameras={"front": "images_1"}, state_dim=D, action_dim=D, non_delta_dims=[D - 1],
                       periodic_dims=[], periodic_range=0.0, controller="ee_abs")
    return Policy(model, exp, info, tok, stats(exp.action.mode, exp.model.horizon), name=exp.spec())


def load(url: str, clients: int, seconds: float, obs: Observation) -> dict:
    lat: list[float] = []
    batches: list[int] = []
    lock = threading.Lock()
    stop = time.perf_counter() + seconds

    def run() -> None:
        c = PolicyClient(url, timeout=60)
        while time.perf_counter() < stop:
            t0 = time.perf_counter()
            _, t = c.act(obs)
            with lock:
                lat.append(1000 * (time.perf_counter() - t0))
                batches.append(int(t["batch"]))
        c.close()

    threads = [threading.Thread(target=run) for _ in range(clients)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    return {"clients": clients, "requests_per_s": len(lat) / seconds, "latency_ms_median": statistics.median(lat),
            "latency_ms_p90": float(np.percentile(lat, 90)), "mean_batch": float(np.mean(batches))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--max-batch", type=int, default=8)
    p.add_argument("--tiny", action="store_true", help="tiny model (a check of the script on a CPU)")
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    pol = policy(a.tiny)
    rng = np.random.default_rng(0)
    obs = Observation({"front": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)},
                      rng.uniform(-1, 1, D).astype(np.float32), PROMPT)
    for n in range(1, a.max_batch + 1):  # capture every batch size's CUDA graph before timing
        pol.act_batch([obs] * n)
    t0 = time.perf_counter()
    for _ in range(20):
        pol.act(obs)
    direct_ms = (time.perf_counter() - t0) / 20 * 1000
    results = {"device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
               "in_process_ms_per_chunk": direct_ms}
    for name, mb in (("batch_1", 1), (f"dynamic_batching_{a.max_batch}", a.max_batch)):
        server = PolicyServer(pol, ServeConfig(port=0, max_batch=mb, batch_wait_ms=2.0)).start()
        PolicyClient(server.url).act(obs)
        one = load(server.url, 1, a.seconds / 2, obs)
        many = load(server.url, a.clients, a.seconds, obs)
        server.shutdown()
        results[name] = {"one_client": one, "concurrent": many}
        print(f"{name}: 1 client {one['requests_per_s']:.1f} req/s ({one['latency_ms_median']:.1f} ms); "
              f"{a.clients} clients {many['requests_per_s']:.1f} req/s, median {many['latency_ms_median']:.1f} ms, "
              f"mean batch {many['mean_batch']:.1f}", flush=True)
    b1, bd = results["batch_1"]["concurrent"], results[f"dynamic_batching_{a.max_batch}"]["concurrent"]
    print(f"in-process {direct_ms:.1f} ms per chunk; dynamic batching vs batch 1 under {a.clients} clients: "
          f"{bd['requests_per_s'] / b1['requests_per_s']:.2f}x requests/s")
    if a.out:
        a.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
