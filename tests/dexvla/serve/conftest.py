from __future__ import annotations

import contextlib
from typing import Iterator

import numpy as np
import pytest

from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
from dexvla.serve.server import PolicyServer, ServeConfig


@contextlib.contextmanager
def running(spec: ScriptedSpec | None = None, **config) -> Iterator[PolicyServer]:
    """A real server on 127.0.0.1 (a free port) running a scripted policy."""
    server = PolicyServer(ScriptedPolicy(spec or ScriptedSpec()), ServeConfig(port=0, **config)).start()
    try:
        yield server
    finally:
        server.shutdown()


@pytest.fixture
def server():
    with running(ScriptedSpec(state_dim=4, horizon=4, gripper_dims=[3], cameras=["front", "wrist"])) as s:
        yield s


def image(h: int = 224, w: int = 224, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
