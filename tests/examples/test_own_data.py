"""A dataset written by hand, the way a lab with its own simulator writes one from the README's schema (two
cameras of different sizes, 80 Hz, actions that are velocity commands in cm/s rather than future states), then
validated, trained on with examples/own_data_exp.py, served over HTTP and asked for actions, which must come back
in the stored commands' space, with their declared meaning."""

from __future__ import annotations

import importlib.util
import json
import logging
from pathlib import Path

import av
import jsonschema
import numpy as np
import pytest

from dexvla.cli import main
from dexvla.data.meta import SCHEMA_FILE
from dexvla.data.reader import DexdataReader
from dexvla.exp.base import BaseExp
from dexvla.policies.runtime import Policy
from dexvla.policies.types import Observation
from dexvla.serve.client import DexClient, PolicyClient
from dexvla.serve.scripted import MeanActionPolicy
from dexvla.serve.server import PolicyServer, ServeConfig

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "own_data_exp.py"
FPS = 80
SIZES = {"front": (32, 48), "wrist": (32, 32)}  # name -> (height, width)
EPISODES, LENGTH = 4, 24
SCALE = 100.0  # commands are cm/s, the state metres


def write_mp4(path: Path, frames: list[np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=FPS)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        for f in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
        out.mux(stream.encode())


def view(state: np.ndarray, h: int, w: int) -> np.ndarray:
    img = np.full((h, w, 3), 40, np.uint8)
    r, c = int(np.clip(state[1], 0, 1) * (h - 6)), int(np.clip(state[0], 0, 1) * (w - 6))
    img[r: r + 6, c: c + 6] = (230, 200, 30)
    return img


def write_by_hand(root: Path) -> dict:
    """meta.json, video/<camera>/<episode>.mp4 and jsonl/<episode>.jsonl, by the documented layout alone."""
    rng = np.random.default_rng(0)
    meta = {"fps": FPS, "robot": "cart2d",
            "cameras": [{"name": n, "height": h, "width": w} for n, (h, w) in SIZES.items()],
            "state_names": ["x", "y", "gripper"], "action_names": ["vx", "vy", "gripper"],
            "action_meaning": "command", "non_delta_dims": [2]}
    (root / "jsonl").mkdir(parents=True)
    (root / "meta.json").write_text(json.dumps(meta, indent=2))
    for e in range(EPISODES):
        name = f"ep_{e:06d}"
        state = np.array([rng.uniform(0.1, 0.3), rng.uniform(0.1, 0.3), 1.0])
        goal = rng.uniform(0.6, 0.9, 2)
        lines, frames = [], {n: [] for n in SIZES}
        for t in range(LENGTH):
            v = np.clip((goal - state[:2]) * 4.0, -1.5, 1.5) * SCALE  # cm/s toward the goal
            grip = 0.0 if t > LENGTH // 2 else 1.0
            for n, (h, w) in SIZES.items():
                frames[n].append(view(state, h, w))
            lines.append({"images_1": {"type": "video", "url": f"front/{name}.mp4", "frame_idx": t},
                          "images_2": {"type": "video", "url": f"wrist/{name}.mp4", "frame_idx": t},
                          "state": [round(float(s), 6) for s in state], "prompt": "move to the goal",
                          "action": [round(float(a), 4) for a in (*v, grip)]})
            state = np.array([*(state[:2] + v / SCALE / FPS), grip])
        for n in SIZES:
            write_mp4(root / "video" / n / f"{name}.mp4", frames[n])
        (root / "jsonl" / f"{name}.jsonl").write_text("".join(json.dumps(ln) + "\n" for ln in lines))
    return meta


def own_data_exp() -> type[BaseExp]:
    spec = importlib.util.spec_from_file_location(EXAMPLE.stem, EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.OwnDataExp


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def sets(*items: str) -> list[str]:
    return [a for s in items for a in ("--set", s)]


def test_a_hand_written_dataset_of_commands_trains_and_serves_in_its_own_space(tmp_path, capsys, caplog):
    root = tmp_path / "cart"
    meta = write_by_hand(root)
    jsonschema.validate(meta, json.loads(SCHEMA_FILE.read_text()))  # the published schema accepts it

    assert main(["data", "validate", str(root)]) == 0
    assert capsys.readouterr().out == ""  # not even a warning
    reader = DexdataReader(root)
    stored = np.concatenate([reader.table(e).action for e in range(reader.num_episodes)])
    assert reader.meta.action_meaning == "command" and reader.meta.fps == FPS
    assert main(["data", "stats", str(root)]) == 0  # auto: the commands as they are, over 16 steps
    assert "absolute actions over 16 steps" in capsys.readouterr().out

    cls = own_data_exp()
    run = tmp_path / "run"
    common = [f"data.dataset_path={root}", f"trainer.output_dir={run}", "trainer.max_steps=40", "trainer.batch_size=8",
              "trainer.save_every=40", "trainer.log_every=10", "trainer.progress=false", "data.num_workers=0",
              "model.vlm.image_size=32", "optimizer.warmup_steps=2", "model.horizon=4"]
    # a mode that would difference commands against the state is refused in one line naming meta.json
    assert cls.main(["--task", "train", *sets(*common, "action.mode=delta")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {root / 'meta.json'}: action_meaning is 'command'") and err.count("\n") == 1
    with caplog.at_level(logging.INFO):
        assert cls.main(["--task", "train", *sets(*common)]) == 0
    said = caplog.text
    assert f"action.mode auto -> absolute: {root / 'meta.json'} declares its actions command" in said
    assert (f"norm stats: computing absolute actions over 4 steps into {run / 'norm_stats.json'} "
            f"({root / 'norm_stats.json'} describes absolute actions over 16 steps") in said
    assert f"`dexvla data stats {root} --action-mode absolute --horizon 4`" in said
    ckpt = run / "checkpoint-00000040"
    exp_json = json.loads((ckpt / "exp.json").read_text())
    assert exp_json["config"]["action"]["mode"] == "absolute" and exp_json["dataset"]["action_meaning"] == "command"

    server = PolicyServer(Policy.from_checkpoint(ckpt, device="cpu"), ServeConfig(port=0)).start()
    try:
        client = PolicyClient(server.url)
        info = client.info()
        assert info.meaning == "command" and info.cameras == ["front", "wrist"] and info.action_dim == 3
        assert {k: tuple(v) for k, v in info.camera_sizes.items()} == SIZES
        lo, hi = stored.min(0), stored.max(0)
        for ep, t in [(0, 0), (1, 5), (3, LENGTH - 1)]:
            s = reader.sample(ep, t, image_keys=["images_1", "images_2"])
            obs = Observation(images={"front": s["images"]["images_1"], "wrist": s["images"]["images_2"]},
                              state=s["state"], prompt=s["prompt"])
            chunk, _timings = client.act(obs, reset=True)
            assert chunk.meaning == "command" and chunk.actions.shape == (4, 3)
            # in the commands' space (cm/s, within what was stored), not the state's (metres, 0..1)
            assert (chunk.actions >= lo - 1e-4).all() and (chunk.actions <= hi + 1e-4).all(), chunk.actions
            assert np.abs(chunk.actions[:, :2]).max() > 2.0, chunk.actions
            # a client executes commands as they are: no integration against the state
            np.testing.assert_array_equal(DexClient(client, "sync").act(obs), chunk.actions[0])
        client.close()
    finally:
        server.shutdown()

    # the baseline to beat: the mean of the stored commands, in their own space
    mean = MeanActionPolicy.from_checkpoint(ckpt)
    assert mean.info().meaning == "command"
    base = mean.act_batch([Observation(images={}, state=np.zeros(3, np.float32), prompt="")])[0]
    np.testing.assert_allclose(base.actions, np.repeat(stored.mean(0, keepdims=True), 4, 0), rtol=1e-5, atol=1e-5)


def test_statistics_written_beside_the_dataset_are_reused_when_they_match(tmp_path, caplog):
    root = tmp_path / "cart"
    write_by_hand(root)
    assert main(["data", "stats", str(root), "--horizon", "4"]) == 0
    cls = own_data_exp()
    exp = cls()
    exp.data.dataset_path, exp.trainer.output_dir, exp.model.horizon = str(root), str(tmp_path / "run"), 4
    with caplog.at_level(logging.INFO):
        stats = exp.norm_stats()
    assert stats.action_mode == "absolute" and stats.horizon == 4
    assert f"norm stats: {root / 'norm_stats.json'} (absolute actions over 4 steps, as this Exp trains)" in caplog.text
    assert not (tmp_path / "run" / "norm_stats.json").exists()
    assert exp.output_dir == tmp_path / "run"
    exp.trainer.output_dir = ""
    assert exp.output_dir == Path("runs/own_data/cart")
