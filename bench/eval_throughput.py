"""Evaluation throughput (issue #5): episodes/hour on the demo suite with 1 and 2 twin worker processes, the
policy a scripted server answering at once (so the figure is the evaluator's: twin physics, rendering at
96x96, the client and the HTTP round trip per chunk; a model's time adds to it).

    python bench/eval_throughput.py [--episodes 10]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
from dexvla.serve.server import PolicyServer, ServeConfig
from dostwins.eval import EvalConfig, evaluate

SPEC = ScriptedSpec(state_dim=7, horizon=8, rate=0.0, gripper_dims=[6], cameras=["front", "wrist"],
                    camera_size=[96, 96], controller="ee_abs")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=10)
    a = p.parse_args()
    server = PolicyServer(ScriptedPolicy(SPEC), ServeConfig(port=0)).start()
    rates = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            r = evaluate(server.url, out, EvalConfig(suite="demo", episodes=a.episodes, workers=workers),
                         progress=False)
            took = time.perf_counter() - t0
        n = r["overall"]["episodes"]
        rates[workers] = n / took * 3600
        print(f"{workers} worker(s): {n} episodes (80 steps each, videos on) in {took:.1f} s = "
              f"{rates[workers]:.0f} episodes/hour", flush=True)
    server.shutdown()
    print(f"2 workers vs 1: {rates[2] / rates[1]:.2f}x")


if __name__ == "__main__":
    main()
