"""Evaluating an openpi policy server: ``dostwins eval openpi://HOST:PORT --suite NAME`` (or ``--policy
openpi://...``).

The evaluator speaks dexvla's HTTP routes, so an openpi server is put behind them: :class:`OpenpiSubmission` is
the :class:`~dostwins.eval.submission.ServerProcess` of a ``dexvla serve --openpi-upstream JSON`` child (the
forwarding policy of :mod:`dexvla.serve.openpi`), and everything else (episodes, records, resume, restarts, the
batched path) is the evaluator's as for a checkpoint. The child's spec is resolved when it first starts, from three
layers, each over the one before:

1. defaults: openpi key ``observation/image`` -> the twin's first view, ``observation/wrist_image`` -> its second
   (the first episode's task's views), ``observation/state`` -> the twin's state, ``prompt`` -> the task's prompt;
   a dexvla server's metadata (its ``openpi_map``) replaces them with its own keys, its cameras taken as twin views
   by name when they all are views of the twin, else in order; action dims, meaning, gripper dims, controller and
   camera sizes from the metadata where it says them;
2. the suite's declaration for its robot (:func:`declare_openpi`);
3. the command line (``--openpi-map KEY=VIEW``, ``--openpi-action-dim``, ``--openpi-meaning``,
   ``--openpi-gripper-dims``, ``--openpi-size``; ``--controller`` as for any submission).

What no layer says: the twin controller's action dims and gripper dims, absolute actions, 224x224 images (openpi's
usual input), the evaluation's default controller (``DEFAULT_CONTROLLER``). A key entry replaces the entries of the
layer below with the same key or the same target (``dexvla_client.openpi_keys.resolve_keys``, the rule the
serving side uses). The server is the submission's: an episode it leaves midway fails (``server error``). The child's
``/healthz`` says whether the server answers, so the next episode finds the child unhealthy and restarts it; a
server that cannot be reached then leaves that episode unscored (``infra_error``, run again on resume), and one
unreachable at the very start is a one-line error (exit 2).
"""

from __future__ import annotations

import json
import logging
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
from dexvla_client.openpi_keys import TARGETS, check_map, default_keys, resolve_keys

from dexvla.data.imagesize import ImageSize
from dexvla.policies.types import ACTION_MEANINGS, PolicyInfo

from .submission import ServerProcess
from .suites import get_suite

log = logging.getLogger("dostwins.eval")
SCHEME = "openpi://"
DEFAULT_SIZE = ImageSize(height=224, width=224)  # what openpi's examples resize their images to
NOT_CAMERAS = TARGETS  # "state", "prompt"


@dataclass(frozen=True)
class OpenpiDeclaration:
    """How a twin talks to an openpi policy server; None (and empty keys) leaves it to the layer below.

    Args:
        keys: openpi observation key -> a view of the twin, "state" or "prompt".
        action_dim: dims taken from the front of each returned action.
        meaning: what the actions are: absolute | delta | relative | command.
        gripper_dims: the action dims that are grippers.
        controller: the twin controller the actions drive.
        size: the size every view is rendered at.
    """

    keys: dict[str, str] = field(default_factory=dict)
    action_dim: int | None = None
    meaning: str | None = None
    gripper_dims: tuple[int, ...] | None = None
    controller: str | None = None
    size: ImageSize | None = None

    def __post_init__(self) -> None:
        check_map(self.keys, "openpi keys")  # the form of the entries
        if self.meaning is not None and self.meaning not in ACTION_MEANINGS:
            raise ValueError(f"openpi action meaning must be one of {list(ACTION_MEANINGS)}, got {self.meaning!r}")
        if self.action_dim is not None and self.action_dim < 1:
            raise ValueError(f"openpi action dims must be at least 1, got {self.action_dim}")

    def to_json(self) -> dict[str, Any]:
        """What an evaluation records of it (part of the submission's identity)."""
        return {"keys": dict(self.keys), "action_dim": self.action_dim, "meaning": self.meaning,
                "gripper_dims": None if self.gripper_dims is None else list(self.gripper_dims),
                "controller": self.controller, "size": self.size.to_wh() if self.size else None}


_DECLARED: dict[tuple[str, str], OpenpiDeclaration] = {}


def declare_openpi(suite: str, robot: str, declaration: OpenpiDeclaration) -> None:
    """Declare how ``robot``'s twins talk to openpi servers in ``suite`` (layer 2 of the module docstring)."""
    _DECLARED[(suite, robot)] = declaration


def suite_declaration(suite: str) -> OpenpiDeclaration:
    """The declaration of the suite's robot (none: an empty one); one suite, one declaration (an evaluation builds
    every episode's twin the same way), so robots declared differently are refused."""
    robots = sorted({e.robot for e in get_suite(suite).episodes(1)})
    found = {r: _DECLARED[(suite, r)] for r in robots if (suite, r) in _DECLARED}
    if len(set(map(repr, found.values()))) > 1:
        raise ValueError(f"suite {suite!r} declares its robots' openpi mappings differently ({', '.join(found)}); "
                         f"an evaluation talks to the server one way: evaluate the robots apart")
    return next(iter(found.values()), OpenpiDeclaration())


def websocket_url(url: str) -> str:
    """``openpi://HOST:PORT`` (or ``ws://``) -> ``ws://HOST:PORT``; ValueError for anything else."""
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme not in ("openpi", "ws") or not parsed.hostname or not parsed.port or parsed.path not in ("", "/"):
        raise ValueError(f"openpi policy server {url!r}: openpi://HOST:PORT expected")
    return f"ws://{parsed.hostname}:{parsed.port}"


def read_metadata(url: str, api_key: str = "", timeout: float = 30.0) -> dict[str, Any]:
    """The metadata an openpi server sends on connect (plain msgpack: numpy arrays in it stay maps; only its
    scalar and list fields are read). ConnectionError when nothing answers or the handshake is refused."""
    from websockets.exceptions import WebSocketException
    from websockets.sync.client import connect

    headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
    try:
        with connect(url, compression=None, max_size=16 * 2**20, additional_headers=headers, open_timeout=timeout,
                     proxy=None) as conn:
            frame = conn.recv(timeout=timeout)
    except (OSError, TimeoutError, WebSocketException) as e:
        raise ConnectionError(f"no openpi policy server answers at {url}: {type(e).__name__}: {e}") from None
    if isinstance(frame, str):
        raise ConnectionError(f"the openpi server at {url} sent text, not its metadata: {frame[:200]}")
    try:
        meta = msgpack.unpackb(frame, raw=False, strict_map_key=False)
    except (ValueError, TypeError, RecursionError):
        raise ConnectionError(f"the openpi server at {url} sent metadata that is not msgpack") from None
    return meta if isinstance(meta, dict) else {}


def _metadata_keys(meta: dict[str, Any], views: list[str]) -> dict[str, str] | None:
    """A dexvla server's ``openpi_map`` with its cameras as twin views (by name if all are views, else in order)."""
    keys = meta.get("openpi_map")
    if not isinstance(keys, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in keys.items()):
        return None
    cams = [t for t in keys.values() if t not in NOT_CAMERAS]
    by_name = all(c in views for c in cams)
    if not by_name and len(cams) > len(views):
        raise ValueError(f"the openpi server takes {len(cams)} cameras ({', '.join(cams)}), the twin has "
                         f"{len(views)} views ({', '.join(views)}); map them with --openpi-map KEY=VIEW")
    return {k: t if t in NOT_CAMERAS or by_name else views[cams.index(t)] for k, t in keys.items()}


def _int_list(value: Any) -> list[int] | None:  # noqa: ANN401 - a metadata field
    if isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        return list(value)
    return None


def _metadata_size(meta: dict[str, Any]) -> ImageSize | None:
    """The recorded size of the first camera a dexvla server's ``openpi_map`` names."""
    sizes, keys = meta.get("camera_sizes"), meta.get("openpi_map")
    if not isinstance(keys, dict) or not isinstance(sizes, dict):
        return None
    for cam in (t for t in keys.values() if t not in NOT_CAMERAS):
        hw = _int_list(sizes.get(cam))
        if hw and len(hw) == 2 and min(hw) > 0:
            return ImageSize(height=hw[0], width=hw[1])
    return None


def upstream_spec(url: str, meta: dict[str, Any], suite: str, layers: list[OpenpiDeclaration],
                  controller: str = "", render_mode: str | None = None, api_key: str = "") -> dict[str, Any]:
    """The ``dexvla serve --openpi-upstream`` spec (``dexvla.serve.openpi.UpstreamSpec`` fields) of the server at
    ``url`` (its metadata ``meta``) in the twins of ``suite``: the layers of the module docstring, then the twin
    (built once, as the evaluation's first episode builds it) for the state, the views and the action dims."""
    from ..env import cached_env
    from ..tasks.base import get_task
    from .runner import twin_setup

    first = get_suite(suite).episodes(1)[0]
    views = list(get_task(first.task).views)
    keys = default_keys(views, state_dim=1)
    keys = _metadata_keys(meta, views) or keys
    for layer in layers:
        named = [t for t in layer.keys.values() if t not in NOT_CAMERAS]
        keys = resolve_keys(layer.keys, views + [t for t in named if t not in views], 1, base=keys, complete=False)
    said = {name: next((getattr(d, name) for d in reversed(layers) if getattr(d, name) is not None), None)
            for name in ("action_dim", "meaning", "gripper_dims", "controller", "size")}
    meaning = said["meaning"] or (meta.get("meaning") if meta.get("meaning") in ACTION_MEANINGS else "absolute")
    cameras = [t for t in keys.values() if t not in NOT_CAMERAS]
    size = said["size"] or _metadata_size(meta) or DEFAULT_SIZE
    wanted = said["controller"] or (meta.get("controller") if isinstance(meta.get("controller"), str) else "") or ""
    info = PolicyInfo(policy="openpi", model=url, action_dim=1, state_dim=0, horizon=0, meaning=meaning,
                      gripper_dims=[], cameras=cameras, image_size=[size.height, size.width], controller=wanted,
                      camera_sizes={c: [size.height, size.width] for c in cameras})
    setup = twin_setup(info, controller, render_mode)  # the controller the evaluation will build the twins with
    env = cached_env(first.task, robot=first.robot, controller=setup.controller, views=setup.views,
                     image_size=setup.size, scene=first.scene or None, render_mode=setup.render_mode)
    state_dim = int(env.controller.state(env.data).shape[0])
    meta_dim = meta.get("action_dim") if isinstance(meta.get("action_dim"), int) else None
    action_dim = said["action_dim"] or meta_dim or env.controller.action_dim
    grippers = said["gripper_dims"]
    if grippers is None:
        grippers = _int_list(meta.get("gripper_dims"))
        grippers = grippers if grippers is not None else env.controller.gripper_dims()
    state_keys = [k for k, t in keys.items() if t == "state"]
    if len(state_keys) > 1:
        raise ValueError(f"openpi keys {', '.join(state_keys)} all carry the state: the twin's state goes to one key")
    horizon = meta.get("horizon") if isinstance(meta.get("horizon"), int) else 0
    name = meta.get("policy") if isinstance(meta.get("policy"), str) and meta.get("policy") else "openpi"
    model = meta.get("model") if isinstance(meta.get("model"), str) and meta.get("model") else url
    return {"url": url, "keys": keys, "cameras": cameras, "camera_sizes": info.camera_sizes, "state_dim": state_dim,
            "action_dim": int(action_dim), "meaning": meaning, "gripper_dims": [int(d) for d in grippers],
            "controller": setup.controller, "robot": first.robot, "horizon": horizon, "policy": name,
            "model": model, "api_key": api_key}


class OpenpiSubmission(ServerProcess):
    """An openpi policy server as a submission: a ``dexvla serve --openpi-upstream`` child in front of it, its spec
    resolved (the server's metadata read) when it first starts, so resuming a finished evaluation connects to
    nothing. Its identity is the server's address and the declaration (not the port the child gets)."""

    def __init__(self, url: str, suite: str, declaration: OpenpiDeclaration | None = None, controller: str = "",
                 render_mode: str | None = None, api_key: str = "", log_path: Path | None = None,
                 start_timeout: float = 120.0):
        super().__init__([], start_timeout=start_timeout, log_path=log_path)
        self.ws_url = websocket_url(url)
        self.suite, self.controller, self.render_mode, self.api_key = suite, controller, render_mode, api_key
        self.declaration = declaration or OpenpiDeclaration()
        self.layers = [suite_declaration(suite), self.declaration]
        self.spec: dict[str, Any] | None = None
        said = {k: v for k, v in self.declaration.to_json().items() if v not in (None, {})}
        address = f"{SCHEME}{self.ws_url[len('ws://'):]}"
        self.identity = address + (f" {json.dumps(said, sort_keys=True)}" if said else "")

    def start(self) -> str:
        if self.spec is None:
            meta = read_metadata(self.ws_url, self.api_key)
            self.spec = upstream_spec(self.ws_url, meta, self.suite, self.layers, self.controller, self.render_mode,
                                      self.api_key)
            log.info("openpi server %s: %s", self.ws_url, json.dumps({k: v for k, v in self.spec.items()
                                                                      if k != "api_key"}))
        else:
            read_metadata(self.ws_url, self.api_key)  # a restart: a one-line error if the server is gone
        self.args = ["--openpi-upstream", json.dumps(self.spec)]
        return super().start()


def declaration_from_args(keys: list[str], action_dim: int | None = None, meaning: str | None = None,
                          gripper_dims: str | None = None, size: list[int] | None = None) -> OpenpiDeclaration:
    """The command line's declaration (``--openpi-map KEY=VIEW`` ..., ``--openpi-gripper-dims 6,13`` or "")."""
    parsed = {}
    for item in keys or []:
        key, sep, target = item.partition("=")
        if not sep or not key.strip() or not target.strip():
            raise ValueError(f"--openpi-map {item!r}: KEY=VIEW expected (an openpi key, then a view, state or prompt)")
        parsed[key.strip()] = target.strip()
    dims = None
    if gripper_dims is not None:
        try:
            dims = tuple(int(d) for d in gripper_dims.split(",") if d.strip())
        except ValueError:
            raise ValueError(f"--openpi-gripper-dims {gripper_dims!r}: comma-separated integers expected") from None
    return OpenpiDeclaration(keys=parsed, action_dim=action_dim, meaning=meaning, gripper_dims=dims,
                             size=ImageSize.from_wh(size) if size else None)


__all__ = ["OpenpiDeclaration", "OpenpiSubmission", "declaration_from_args", "declare_openpi", "read_metadata",
           "suite_declaration", "upstream_spec", "websocket_url"]
