"""The policies that read FAST action tokens (pi0.5, the discrete policy with ``action_tokenizer`` fast) through real
training runs: the vocabulary is fitted on the data once and saved with every checkpoint as ``fast_tokenizer.json``
(sealed by the manifest), a reloaded checkpoint acts as the one saved, a served one answers over HTTP what it gives in
process, and a checkpoint that lost the file is refused naming it. Plus the discrete policy's FAST decoding: greedy
tokens up to the end token give back the decoded target once the tokens are learnt."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dexvla.checkpoint_files import MANIFEST_FILE, CheckpointError, write_manifest
from dexvla.exp.run import TOKENIZER_DIR
from dexvla.models.fast import FAST_FILE, FastTokenizer
from dexvla.policies.action_tokens import decode_fast, fast_targets
from dexvla.policies.runtime import Policy
from dexvla.policies.types import Observation
from dexvla.serve.client import PolicyClient
from dexvla.serve.server import PolicyServer, ServeConfig

from ...checkpoints import copy_checkpoint, train_tiny_checkpoint
from .helpers import batch, tiny_policy

RUNS = {"pi05": ("pi05", ()),
        "discrete_fast": ("discrete", ("model.action_tokenizer=fast", "model.fast.max_tokens=32"))}
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module", params=sorted(RUNS))
def checkpoint(request, tmp_path_factory):
    name, overrides = RUNS[request.param]
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return train_tiny_checkpoint(tmp_path_factory.mktemp(request.param), policy=name, steps=2, overrides=overrides)
    finally:
        torch.set_num_threads(n)


def observation(policy: Policy, t: int) -> Observation:
    rng = np.random.default_rng(t)
    images = {name: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for name in policy.cameras}
    state = np.linspace(-0.3, 0.6, policy.dataset.state_dim, dtype=np.float32) + 0.05 * t
    return Observation(images, state, "pick up the cube", step=t)


def test_the_vocabulary_is_fitted_once_and_saved_with_the_checkpoint(checkpoint):
    fitted = FastTokenizer.load(checkpoint.parent / TOKENIZER_DIR)  # what training fitted on the dataset
    saved = FastTokenizer.load(checkpoint)
    assert saved.to_json() == fitted.to_json() and saved.horizon == 4
    assert FAST_FILE in json.loads((checkpoint / MANIFEST_FILE).read_text())["files"]


def test_a_reloaded_checkpoint_acts_as_saved_and_serves_the_same(checkpoint):
    first = Policy.from_checkpoint(checkpoint, device="cpu", seed=3)
    again = Policy.from_checkpoint(checkpoint, device="cpu", seed=3)
    obs = [observation(first, t) for t in range(2)]
    chunks = [first.act(o).actions for o in obs]
    assert chunks[0].shape == (4, first.dataset.action_dim) and np.isfinite(chunks[0]).all()
    for o, chunk in zip(obs, chunks):
        np.testing.assert_array_equal(again.act(o).actions, chunk)
    server = PolicyServer(Policy.from_checkpoint(checkpoint, device="cpu", seed=3), ServeConfig(port=0)).start()
    try:
        client = PolicyClient(server.url)
        assert client.info().policy == first.model.name
        served, _ = client.act(obs[0])
        np.testing.assert_allclose(served.actions, chunks[0], rtol=0, atol=1e-6)
        client.close()
    finally:
        server.shutdown()


def test_a_checkpoint_without_its_fast_file_is_refused_naming_it(checkpoint, tmp_path):
    broken = copy_checkpoint(checkpoint, tmp_path / "broken")
    (broken / FAST_FILE).unlink()
    write_manifest(broken)
    with pytest.raises(CheckpointError, match=f"{broken / FAST_FILE}: missing; .* needs the FAST tokenizer"):
        Policy.from_checkpoint(broken, device="cpu")


def test_the_discrete_policy_decodes_its_learnt_tokens_up_to_the_end_token():
    """Overfit on one batch until every FAST token is right: greedy decoding with the KV cache then emits the target
    sequence, stops at its end token, and the chunk is exactly the FAST decode of the targets."""
    torch.manual_seed(0)
    policy, proc = tiny_policy("discrete", action_tokenizer="fast")
    b = batch(proc)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    for _ in range(200):
        loss, metrics = policy(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if metrics["token_acc"] == 1.0:
            break
    assert metrics["token_acc"] == 1.0, metrics
    policy.eval()
    want = decode_fast(policy.fast, fast_targets(policy.fast, b, policy.cfg.fast.max_tokens), b["action_dim_mask"],
                       policy.cfg.action_dim)
    torch.testing.assert_close(policy.predict(b), want)
    real = b["action_dim_mask"][:, None, :].expand_as(want) & ~b["action_is_pad"][:, :, None]
    assert float((want - b["actions"]).abs()[real].max()) <= 2.0 / (2 * policy.cfg.fast.scale)  # sqrt(4)/(2 scale)
