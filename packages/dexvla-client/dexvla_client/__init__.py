"""dexvla-client: the light client of dexvla policy servers (``dexvla serve``), on numpy, msgpack and the standard
library alone, for environments that cannot hold dexvla itself (a benchmark's own Python and simulator).

    from dexvla_client import DexClient
    client = DexClient("http://127.0.0.1:8000", scheme="temporal")   # sync | temporal | adaptive | async_blend | rtc
    client.reset()
    action = client.act({"images": {"front": rgb}, "state": state, "prompt": "pick up the cube"})

dexvla's own clients (``dexvla.serve.client``) are these classes.
"""

from importlib.metadata import PackageNotFoundError, version as _version

from .actions import ACTION_MODES, absolute, from_delta, to_delta
from .client import PolicyClient, ServerError
from .schemes import SCHEME_ALIASES, SCHEMES, DexClient
from .types import ACTION_MEANINGS, ActionChunk, Observation, PolicyInfo
from .wire import check_actions, encode_png, raw_image

try:
    __version__ = _version("dexvla-client")
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["ACTION_MEANINGS", "ACTION_MODES", "ActionChunk", "DexClient", "Observation", "PolicyClient", "PolicyInfo",
           "SCHEMES", "SCHEME_ALIASES", "ServerError", "__version__", "absolute", "check_actions", "encode_png",
           "from_delta", "raw_image", "to_delta"]
