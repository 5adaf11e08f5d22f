"""``dostwins eval --in-process``: the policy loaded in the evaluator's process (verified as the served one is) and
asked once per step for every world's chunk as one batch. Against the served path (real ``dexvla serve`` children,
real twins): the same records, videos and resume, and the same actions - exactly where the batches compute the same
thing (a scripted policy: stateless, stateful, every scheme, its faults; a checkpoint one world at a time), to float
rounding for a checkpoint's batched forward pass (the first chunk; the twins then diverge, see
test_a_checkpoint_batched_in_process)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dexvla.data.video import VideoDecoder
from dostwins.cli import main as dostwins_main
from dostwins.eval import EvalConfig, ServerProcess, evaluate, for_checkpoint
from dostwins.eval.results import read_records
from dostwins.eval.submission import checkpoint_args, checkpoint_identity, in_process
from dostwins.sim.batch import TwinBatch

from ...checkpoints import copy_checkpoint, edit_json, flip_last_byte

pytestmark = pytest.mark.usefixtures("one_torch_thread")

HOLD = {"state_dim": 7, "horizon": 8, "rate": 0.004, "gripper_dims": [6], "gripper": 1.0,
        "cameras": ["front", "wrist"], "camera_size": [32, 32], "controller": "ee_abs"}
PER_RUN = ("policy_ms", "env_ms", "wall_s", "url")  # timings, and the server's URL ("in-process" in process)


@pytest.fixture
def actions(monkeypatch) -> dict[int, list[np.ndarray]]:
    """Every action a batch of twins is stepped with, by episode seed (the real step runs)."""
    seen: dict[int, list[np.ndarray]] = {}
    step = TwinBatch.step

    def recording(self, acts, isolate=False):
        for w, a in acts.items():
            seen.setdefault(self.worlds[w].rng.bit_generator.seed_seq.entropy, []).append(np.array(a))
        return step(self, acts, isolate)

    monkeypatch.setattr(TwinBatch, "step", recording)
    return seen


def _run(submission, out: Path, seen: dict, **cfg) -> tuple[dict, dict, dict]:
    """(records by key without their timings, the actions by seed, eval.json) of an evaluation into ``out``."""
    seen.clear()
    evaluate(submission, out, EvalConfig(**{"suite": "demo", "video": False, **cfg}), progress=False)
    recs = {k: {f: v for f, v in r.items() if f not in PER_RUN} for k, r in read_records(out).items()}
    return recs, {s: np.stack(a) for s, a in seen.items()}, json.loads((out / "eval.json").read_text())


def _served(args: list[str], out: Path, seen: dict, **cfg) -> tuple[dict, dict, dict]:
    server = ServerProcess(args)
    try:
        return _run(server, out, seen, **cfg)
    finally:
        server.stop()


@pytest.mark.parametrize("spec,scheme", [(HOLD, "sync"), ({**HOLD, "stateful": True}, "sync"),
                                         (HOLD, "async_blend"), ({**HOLD, "horizon": 4}, "temporal")])
def test_a_scripted_policy_in_process_acts_as_served(spec, scheme, tmp_path, actions):
    """5 episodes on 3 worlds (two start as others end): the records and every action of the served evaluation, one
    batch per step that needs chunks (the stateful one: each episode's own state, as the server keeps it)."""
    args = ["--scripted", json.dumps(spec)]
    cfg = {"episodes": 5, "max_steps": 20, "worlds": 3, "scheme": scheme}
    served, served_actions, served_meta = _served(args, tmp_path / "served", actions, **cfg)
    policy = in_process(args)
    local, local_actions, local_meta = _run(policy, tmp_path / "local", actions, **cfg)
    assert local == served and len(local) == 5
    assert local_actions.keys() == served_actions.keys()
    for seed, a in served_actions.items():
        np.testing.assert_array_equal(local_actions[seed], a, err_msg=f"seed {seed}")
    assert local_meta["submission"] == served_meta["submission"] == " ".join(args)
    assert local_meta["backend"] == {"name": "mujoco", "worlds": 3, "in_process": True}
    chunks = {"sync": 3, "async_blend": 5, "temporal": 20}[scheme]  # requests per 20-step episode
    assert policy.batches < 5 * chunks  # worlds asking at one step share a batch


@pytest.mark.parametrize("fault,reason", [("nan", "malformed actions: actions hold NaN or infinite values at step 0"),
                                          ("error", "server error: HTTP 500: policy failed: RuntimeError: scripted "
                                                    "fault at step 0")])
def test_a_failing_policy_fails_its_episodes_as_served(fault, reason, tmp_path, actions):
    args = ["--scripted", json.dumps({**HOLD, "fault": fault})]
    served, *_ = _served(args, tmp_path / "served", actions, episodes=3, max_steps=8, worlds=2)
    local, *_ = _run(in_process(args), tmp_path / "local", actions, episodes=3, max_steps=8, worlds=2)
    assert local == served
    assert {r["failure"] for r in local.values()} == {reason}


@pytest.fixture(scope="module")
def twin_checkpoint(tiny_checkpoint, tmp_path_factory) -> Path:
    """The tiny checkpoint with its cameras named as the twin's views (front, wrist; re-sealed)."""
    ck = copy_checkpoint(tiny_checkpoint, tmp_path_factory.mktemp("twin_checkpoint") / "ck")

    def views(exp):
        ds = exp["dataset"]
        for k in ("cameras", "camera_sizes"):
            ds[k] = dict(zip(("front", "wrist"), ds[k].values(), strict=True))

    edit_json(ck, "exp.json", views)
    return ck


def test_a_checkpoint_in_process_one_world_at_a_time_is_the_served_one(twin_checkpoint, tmp_path, actions):
    """Batches of one observation: bit for bit the served path's actions and records, videos in the same place;
    the evaluation is the same submission (either path resumes it), and a resume runs only what is missing."""
    cfg = {"episodes": 2, "max_steps": 8, "video": True}
    served, served_actions, _ = _run(for_checkpoint(twin_checkpoint, device="cpu"), tmp_path / "served", actions,
                                     **cfg)
    out = tmp_path / "local"
    policy = in_process(checkpoint_args(twin_checkpoint, device="cpu"), checkpoint_identity(twin_checkpoint))
    local, local_actions, meta = _run(policy, out, actions, **cfg)
    assert local == served
    assert all((out / r["video"]).exists() for r in local.values())
    for seed, a in served_actions.items():
        np.testing.assert_array_equal(local_actions[seed], a, err_msg=f"seed {seed}")
    assert meta["submission"] == str(twin_checkpoint.resolve()) and meta["policy"]["policy"] == "oft"
    assert {r["url"] for r in read_records(out).values()} == {"in-process"}
    lines = (out / "episodes.jsonl").read_text().splitlines()
    (out / "episodes.jsonl").write_text(lines[0] + "\n")
    again, again_actions, _ = _run(policy, out, actions, **cfg)
    assert again == local and set(again_actions) == set(local_actions) - {json.loads(lines[0])["seed"]}


def test_a_checkpoint_batched_in_process(twin_checkpoint, tmp_path, actions, monkeypatch):
    """4 worlds: one forward pass per step that needs chunks (2 of 4 observations each here). The batched pass rounds
    differently from 4 passes of one (~1e-6): the first chunks are the served ones to that, and the twins then take
    their own course (the tiny model's actions are far out of reach, and the IK's iterations change with them)."""
    cfg = {"episodes": 4, "max_steps": 8, "worlds": 4}
    served, served_actions, _ = _served(checkpoint_args(twin_checkpoint, device="cpu"), tmp_path / "served", actions,
                                        **cfg)
    policy = in_process(checkpoint_args(twin_checkpoint, device="cpu"), checkpoint_identity(twin_checkpoint))
    policy.load()
    sizes = []
    act_batch = policy.policy.act_batch
    monkeypatch.setattr(policy.policy, "act_batch", lambda obs: sizes.append(len(obs)) or act_batch(obs))
    local, local_actions, _ = _run(policy, tmp_path / "local", actions, **cfg)
    assert sizes == [4, 4]  # horizon 4, 8 steps: every world asks at steps 0 and 4
    assert local.keys() == served.keys()
    for k, r in served.items():
        assert local[k].keys() == r.keys() and local[k]["steps"] == r["steps"] == 8
    for seed, a in served_actions.items():
        np.testing.assert_allclose(local_actions[seed][:4], a[:4], rtol=0, atol=1e-5, err_msg=f"seed {seed}")


def test_a_damaged_checkpoint_is_refused_in_process_as_served(tiny_checkpoint, tmp_path, capsys):
    flipped = copy_checkpoint(tiny_checkpoint, tmp_path / "flipped")
    flip_last_byte(flipped / "model.safetensors")  # same size: only the sha256 tells
    quick = ["--suite", "demo", "--episodes", "1", "--max-steps", "2", "--no-video", "--device", "cpu", "--in-process"]
    assert dostwins_main(["eval", str(flipped), *quick, "--out", str(tmp_path / "e1")]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and f"{flipped / 'model.safetensors'}: sha256 " in err[0], err
    assert not (tmp_path / "e1").exists()
    old = copy_checkpoint(tiny_checkpoint, tmp_path / "old")
    (old / "manifest.json").unlink()
    assert dostwins_main(["eval", str(old), *quick, "--mean-action", "--out", str(tmp_path / "e2")]) == 2
    assert f"{old / 'manifest.json'}: missing, so the checkpoint cannot be verified" in capsys.readouterr().err
    assert dostwins_main(["eval", "http://127.0.0.1:9", *quick, "--out", str(tmp_path / "e3")]) == 2
    assert "--in-process loads a checkpoint folder (or --scripted) in this process" in capsys.readouterr().err
    assert dostwins_main(["eval", "--scripted", json.dumps(HOLD), *quick, "--workers", "2",
                          "--out", str(tmp_path / "e4")]) == 2
    assert "an in-process policy runs in the evaluator's process, not in 2 worker processes" in \
        capsys.readouterr().err


@pytest.mark.xdist_group("mjwarp")
def test_a_checkpoint_in_process_reads_the_device_cameras_where_they_are(twin_checkpoint, tmp_path, actions,
                                                                         monkeypatch):
    """mjwarp worlds with their cameras rendered on the device: the in-process policy is given the device's images
    (torch views of the batch's render buffers, no host copy) and acts as the served policy given host copies of
    the same render; the video's frames are the episode's own (copied before the next render overwrites them)."""
    cfg = {"episodes": 2, "max_steps": 8, "worlds": 2, "backend": "mjwarp", "sim_device": "cpu",
           "cameras_on_device": True}
    served, served_actions, _ = _served(checkpoint_args(twin_checkpoint, device="cpu"), tmp_path / "served", actions,
                                        **cfg)
    policy = in_process(checkpoint_args(twin_checkpoint, device="cpu"), checkpoint_identity(twin_checkpoint))
    policy.load()
    seen, buffers = [], []
    act_batch, init = policy.policy.act_batch, TwinBatch.__init__

    def keep(self, *a, **kw):
        init(self, *a, **kw)
        buffers.append(self)

    def looking(obs):
        cams = buffers[-1].cameras.torch()
        for o in obs:
            for v, img in o.images.items():
                own = cams[v]
                seen.append(isinstance(img, torch.Tensor) and img.untyped_storage().data_ptr()
                            == own.untyped_storage().data_ptr())
        return act_batch(obs)

    monkeypatch.setattr(TwinBatch, "__init__", keep)
    monkeypatch.setattr(policy.policy, "act_batch", looking)
    local, local_actions, _ = _run(policy, tmp_path / "local", actions, video=True, **cfg)
    assert seen and all(seen), seen  # every image the policy read was the device's own buffer
    assert buffers[-1].device_images
    assert local.keys() == served.keys()
    for seed, a in served_actions.items():
        np.testing.assert_allclose(local_actions[seed][:4], a[:4], rtol=0, atol=1e-5, err_msg=f"seed {seed}")
    for k, r in local.items():
        video = VideoDecoder(tmp_path / "local" / r["video"])
        assert len(video) == r["steps"] and not np.array_equal(video.get(0), video.get(len(video) - 1)), k
        video.close()  # (frames kept as views would all be the last render)
