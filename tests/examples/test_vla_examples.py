"""The six policy Exp scripts (the discrete one also with FAST action tokens): a tiny run of each (norm_stats, train,
check, inference = a real server that answers a Dexbotic request) through the command-line interface, proving every
config field of every Exp is read; and (slow) each policy's loss falls 10x within a few minutes on data collected in
a twin."""

from __future__ import annotations

import importlib.util
import json
import socket
import threading
import time
from pathlib import Path

import numpy as np

import pytest

from dexvla.data.reader import DexdataReader
from dexvla.exp.base import BaseExp
from dexvla.fields import all_fields, track_reads
from dexvla.serve.client import PolicyClient
from dexvla.serve.server import PolicyServer

from ..twins import collect_twin

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
SCRIPTS = {"discrete": "discrete_pick_cube_exp.py", "cogact": "cogact_pick_cube_exp.py", "oft": "oft_pick_cube_exp.py",
           "pi0": "pi0_pick_cube_exp.py", "memvla": "memvla_push_buttons_exp.py", "pi05": "pi05_pick_cube_exp.py",
           "discrete_fast": "discrete_pick_cube_exp.py"}
EXTRA = {"discrete_fast": ["model.action_tokenizer=fast"]}  # a variant's settings, in the tiny runs and the slow ones
TINY = ["trainer.batch_size=4", "trainer.save_every=2", "trainer.log_every=1", "trainer.progress=false",
        "data.num_workers=0", "model.vlm.image_size=32", "inference.num_samples=2", "optimizer.warmup_steps=1"]
TINY_MODEL = {"memvla": ["model.group_size=2"], "pi0": ["model.horizon=4"], "pi05": ["model.horizon=4"],
              "discrete_fast": ["model.fast.max_tokens=32"]}


def exp_class(policy: str) -> type[BaseExp]:
    path = EXAMPLES / SCRIPTS[policy]
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    classes = [v for v in vars(module).values() if isinstance(v, type) and issubclass(v, BaseExp)
               and v.__module__ == module.__name__]
    assert len(classes) == 1, classes
    return classes[0]


def args(*sets: str) -> list[str]:
    return [a for s in sets for a in ("--set", s)]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("policy", sorted(SCRIPTS))
def test_example_runs_and_reads_every_field(policy, twin_dataset, tmp_path, capsys):
    cls = exp_class(policy)
    common = [f"data.dataset_path={twin_dataset}", f"trainer.output_dir={tmp_path / 'run'}", "trainer.max_steps=2",
              *TINY, *TINY_MODEL.get(policy, []), *EXTRA.get(policy, [])]
    with track_reads() as reads:
        assert cls.main(["--task", "norm_stats", *args(*common)]) == 0
        assert cls.main(["--task", "train", *args(*common)]) == 0
        assert cls.main(["--task", "check", *args(*common)]) == 0
        out = capsys.readouterr().out
        response = serve_and_ask(cls, common, twin_dataset)
    result = json.loads(out[out.index("{"):out.rindex("}") + 1])
    assert result["samples"] == 2
    assert result["first_action_mae"] == pytest.approx(first_action_mae(result["checkpoint"], twin_dataset, 2),
                                                       rel=1e-5, abs=1e-6)
    horizon = 4 if policy in ("pi0", "pi05") else cls().model.horizon
    action_dim = DexdataReader(twin_dataset).table(0).action.shape[1]
    assert response.shape == (horizon, action_dim) and np.isfinite(response).all()
    assert (tmp_path / "run" / "checkpoint-00000002" / "model.safetensors").exists()
    unread = [path for path, owner, name in all_fields(cls) if (owner, name) not in reads]
    assert not unread, f"config fields nothing reads: {unread}"


def first_action_mae(checkpoint: str, dataset, n: int, seed: int = 0) -> float:
    """What ``--task check`` reports, computed here from its definition: the mean absolute error of the first
    action of the checkpoint's chunk against the recorded action, on ``n`` frames drawn with ``seed``."""
    from dexvla.policies.runtime import Policy
    from dexvla.policies.types import Observation

    policy = Policy.from_checkpoint(checkpoint, device="cpu", seed=seed)
    reader = DexdataReader(dataset)
    errs = []
    for index in np.random.default_rng(seed).choice(len(reader), size=n, replace=False):
        ep, t = reader.locate(int(index))
        s = reader.sample(ep, t, image_keys=list(policy.cameras.values()))
        policy.reset()
        chunk = policy.act(Observation(images=s["images"], state=s["state"], prompt=s["prompt"]))
        errs.append(np.abs(chunk.actions[0] - s["actions"][0]).mean())
    assert all(e > 0 for e in errs)
    return float(np.mean(errs))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_and_ask(cls: type[BaseExp], common: list[str], dataset: Path) -> np.ndarray:
    """``--task inference`` in a thread; one Dexbotic /process_frame request with a dataset frame; stop."""
    port = free_port()
    before = set(PolicyServer.live)
    argv = ["--task", "inference", *args(*common, f"inference.port={port}")]
    thread = threading.Thread(target=cls.main, args=(argv,), daemon=True)
    thread.start()
    client = PolicyClient(f"http://127.0.0.1:{port}", timeout=30)
    deadline = time.monotonic() + 60
    while not client.health():
        assert thread.is_alive() and time.monotonic() < deadline, "the inference server did not come up"
        time.sleep(0.05)
    reader = DexdataReader(dataset)
    keys = {c.name: c.key for c in reader.meta.cameras}
    s = reader.sample(0, 0, image_keys=list(keys.values()))
    try:
        images = [s["images"][keys[name]] for name in client.info().cameras]  # in the policy's camera order
        return client.process_frame(images, s["prompt"], s["state"], first=True)
    finally:
        client.close()
        for server in set(PolicyServer.live) - before:
            server.shutdown()
        thread.join(timeout=10)


def test_print_config_and_bad_overrides(capsys):
    cls = exp_class("cogact")
    assert cls.main(["--print-config", "--set", "optimizer.lr=0.5"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert "(policy cogact)" in printed[0]
    assert [line for line in printed if line.startswith("optimizer.lr = 0.5 ") and "# peak learning rate" in line]
    assert [line for line in printed if line.startswith('data.dataset_path = "data/pick_cube_abs" ')]  # the script's
    for bad, message in [("trainer.nope=1", "unknown field 'nope'"), ("model.dit_size=Q", "unknown DiT size"),
                         ("trainer.max_steps=ten", "expected an integer")]:
        with pytest.raises(SystemExit):
            cls.main(["--print-config", "--set", bad])
        assert message in capsys.readouterr().err


# ------------------------------------------------------------------ slow: the loss falls 10x
@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    root = tmp_path_factory.mktemp("collected")
    return {"pick_cube": collect_twin(root / "pick_cube", "pick_cube", episodes=30, size=96),
            "push_buttons": collect_twin(root / "push_buttons", "push_buttons", episodes=30, size=96)}


@pytest.mark.slow
@pytest.mark.parametrize("policy", sorted(SCRIPTS))
def test_loss_falls_tenfold(policy, collected, tmp_path):
    cls = exp_class(policy)
    task = "push_buttons" if policy == "memvla" else "pick_cube"
    out = tmp_path / "run"
    assert cls.main(["--task", "train", *args(f"data.dataset_path={collected[task]}", f"trainer.output_dir={out}",
                                              "trainer.progress=false", "trainer.log_every=1",
                                              *EXTRA.get(policy, []))]) == 0
    losses = [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    first, last = sum(losses[:10]) / 10, sum(losses[-100:]) / 100  # the first 10 steps, the last 100
    assert last <= first / 10, f"{policy}: loss {first:.4f} -> {last:.4f}"
