"""``predict`` captured as one CUDA graph (dexvla.policies.graphed) gives what eager ``predict`` gives with the same
starting noise, for every policy it captures, with and without a spatial readout; and pi0.5, not captured yet, is
tried the same way so the GPU run says whether it can be."""

from __future__ import annotations

import pytest
import torch

from dexvla.policies import graphed
from dexvla.policies.graphed import GRAPHABLE, GraphedPredict

from .helpers import batch, tiny_policy

pytestmark = pytest.mark.gpu
CANDIDATES = ("pi05",)  # policies whose predict should capture; GRAPHABLE gets them once this test passes on a GPU


@pytest.mark.parametrize("readout", [0, 2])
@pytest.mark.parametrize("name", [*GRAPHABLE, *CANDIDATES])
def test_a_captured_predict_gives_what_eager_predict_gives(name, readout, monkeypatch):
    if name not in GRAPHABLE:
        monkeypatch.setattr(graphed, "GRAPHABLE", (*GRAPHABLE, name))
    policy, proc = tiny_policy(name, readout_views=readout)
    policy = policy.cuda().eval()
    b = {k: v.cuda() if isinstance(v, torch.Tensor) else v for k, v in batch(proc, n=2).items()}
    graph = GraphedPredict(policy, b)
    other = {**b, "pixels": torch.flip(b["pixels"], dims=[0])}  # new inputs copied into the captured buffers
    for seed, inputs in ((0, b), (1, b), (0, other)):
        got = graph(inputs, generator=torch.Generator(device="cuda").manual_seed(seed))
        seeded = torch.Generator(device="cuda").manual_seed(seed)
        noise = torch.empty(got.shape, device="cuda").normal_(generator=seeded)  # as the graph draws it
        torch.testing.assert_close(got, policy.predict(inputs, noise=noise), rtol=1e-4, atol=1e-4)
