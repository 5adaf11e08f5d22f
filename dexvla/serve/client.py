"""Talking to a policy server: :class:`PolicyClient` (one request, one chunk) and :class:`DexClient` (one
action per control step, from chunks, by the execution schemes ``SCHEMES``: sync, temporal, adaptive, async_blend).

    client = DexClient("http://127.0.0.1:8000", scheme="temporal")
    client.reset()
    action = client.act(obs)          # obs: Observation or {"images", "state", "prompt"}

These are the light client's classes (``dexvla_client``, packages/dexvla-client: numpy, msgpack and the standard
library, so a benchmark's own environment installs them without dexvla), re-exported: one implementation. The
schemes are described in :mod:`dexvla_client.schemes`.
"""

from __future__ import annotations

from dexvla_client.actions import absolute
from dexvla_client.client import PolicyClient, ServerError
from dexvla_client.schemes import SCHEME_ALIASES, SCHEMES, DexClient
from dexvla_client.wire import multipart

__all__ = ["SCHEMES", "SCHEME_ALIASES", "DexClient", "PolicyClient", "ServerError", "absolute", "multipart"]
