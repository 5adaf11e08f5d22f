"""``dexvla serve``: put a checkpoint (or a scripted / mean-action policy) behind the inference service."""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import sys
from pathlib import Path

from ..checkpoint_files import EXP_FILE, CheckpointError, read_json_file
from ..config import InferenceConfig
from ..fields import coerce
from ..data.errors import DexdataError
from ..policies.checkpoint import read_checkpoint
from .protocol import Limits
from .scripted import MeanActionPolicy, ScriptedPolicy
from .server import PolicyServer, Servable, ServeConfig

MALLOC_ARENAS = 2  # glibc malloc arenas of the server process (see limit_malloc_arenas)
M_ARENA_MAX = -8  # glibc's mallopt parameter number


def add_parser(sub: argparse._SubParsersAction) -> None:
    d = ServeConfig()
    p = sub.add_parser("serve", help="serve a checkpoint over HTTP (/process_frame, /v1/act, /v1/info, /healthz) "
                                     "and, with --protocol openpi, openpi's websocket protocol",
                       description="Serve a policy over HTTP: Dexbotic's POST /process_frame, typed POST /v1/act "
                                   "(JSON or msgpack), GET /v1/info and GET /healthz. Binds 127.0.0.1 unless told "
                                   "otherwise. Prints 'serving ... on URL' once it accepts requests. With "
                                   "--protocol openpi the same process also speaks openpi's websocket protocol "
                                   "(metadata on connect, msgpack-numpy observations in, {'actions': [T, D]} out, "
                                   "GET /healthz) on its own port, --port, in front of the same model and batching; "
                                   "the HTTP routes then move to --http-port, and a second line 'serving ... over "
                                   "openpi on ws://HOST:PORT' follows the first.")
    p.add_argument("checkpoint", nargs="?", type=Path,
                   help="checkpoint folder (from training); refused, before anything in it is loaded, when a file "
                        "is missing or of another size than its manifest.json records, when its JSON names custom "
                        "code (auto_map), or when exp.json's dims disagree with norm_stats.json")
    p.add_argument("--mean-action", action="store_true",
                   help="serve the checkpoint's mean action instead of its model (the baseline to beat)")
    p.add_argument("--dataset", default="", metavar="NAME",
                   help="a checkpoint trained on several datasets: the one to serve, by its name or robot (default: "
                        "the first); its dims, cameras and stats are what /v1/info announces and requests use")
    p.add_argument("--verify", action="store_true",
                   help="also check every file's sha256 against the checkpoint's manifest.json (reads the whole "
                        "folder); refuses a checkpoint saved without a manifest")
    p.add_argument("--scripted", metavar="JSON", help="serve a scripted policy (dexvla.serve.scripted.ScriptedSpec "
                                                      "fields as JSON) instead of a checkpoint; for testing clients")
    p.add_argument("--openpi-upstream", metavar="JSON",
                   help="serve an openpi policy server (dexvla.serve.openpi.UpstreamSpec fields as JSON: its ws:// "
                        "url, which openpi key carries which camera, the state, the prompt, and what its actions "
                        "are) over the HTTP routes instead of a checkpoint; what `dostwins eval openpi://...` runs")
    p.add_argument("--host", default=d.host, help=f"address to bind (default: {d.host})")
    p.add_argument("--port", type=int, default=d.port,
                   help=f"port (default: {d.port}; 0: any free one); with --protocol openpi, the websocket's")
    p.add_argument("--protocol", choices=("http", "openpi"), default="http",
                   help="http: the HTTP routes alone; openpi: also openpi's websocket protocol on --port, the HTTP "
                        "routes on --http-port, in this one process (default: http)")
    p.add_argument("--http-port", type=int,
                   help="with --protocol openpi: the HTTP routes' port (default: --port + 1; 0 when --port is 0)")
    p.add_argument("--openpi-map", action="append", default=[], metavar="KEY=TARGET",
                   help="with --protocol openpi: openpi observation KEY carries TARGET, a camera of the policy, "
                        "'state' or 'prompt' (repeatable); replaces the entry of the checkpoint's "
                        "inference.openpi_map (or the default) with that key or target. Defaults: "
                        "observation/image -> the first camera, observation/wrist_image -> the second, "
                        "observation/<camera> -> any further one, observation/state -> state, prompt -> prompt")
    p.add_argument("--token", default=os.environ.get("DEXVLA_TOKEN", ""),
                   help="require 'Authorization: Bearer TOKEN' (the openpi websocket's handshake: 'Api-Key TOKEN' or "
                        "'Bearer TOKEN'; default: $DEXVLA_TOKEN; none if unset)")
    p.add_argument("--threads", type=int, default=d.threads,
                   help=f"requests served at once; idle keep-alive connections hold none (default: {d.threads})")
    p.add_argument("--max-connections", type=int, default=d.max_connections,
                   help=f"keep-alive connections kept open (default: {d.max_connections})")
    p.add_argument("--max-batch", type=int, default=d.max_batch,
                   help=f"batch up to N concurrent requests (default: {d.max_batch})")
    p.add_argument("--batch-wait-ms", type=float, default=d.batch_wait_ms,
                   help=f"how long a batch waits to fill (default: {d.batch_wait_ms:g})")
    p.add_argument("--idle-timeout-s", type=float, default=d.idle_timeout_s,
                   help=f"close a keep-alive connection idle this long (default: {d.idle_timeout_s:g})")
    p.add_argument("--request-timeout-s", type=float, default=d.request_timeout_s,
                   help="a request's head and body must arrive within this many seconds of its first byte, else "
                        f"408 (default: {d.request_timeout_s:g})")
    mb = d.limits.max_request_bytes / 2**20
    p.add_argument("--max-request-mb", type=float, default=mb, help=f"largest request body (default: {mb:g} MiB)")
    p.add_argument("--max-image-pixels", type=int, default=d.limits.max_image_pixels,
                   help="largest image (width x height), checked before decoding (default: the larger of Full HD "
                        "and 16x the policy's largest image)")
    inf = InferenceConfig()
    p.add_argument("--device", default=inf.device, help=f"cpu, cuda, cuda:N or auto (default: {inf.device})")
    p.add_argument("--seed", type=int, default=inf.seed,
                   help=f"seed of the policy's sampling noise (default: {inf.seed})")
    p.add_argument("--no-cuda-graphs", action="store_true", help="run the model eagerly on a GPU")
    p.add_argument("-v", "--verbose", action="store_true", help="log every request")
    p.set_defaults(func=_serve)


def load_servable(args: argparse.Namespace) -> Servable:
    """The policy ``args`` name: scripted, a checkpoint's mean action (neither loads torch) or its model."""
    upstream = getattr(args, "openpi_upstream", None)
    if upstream is not None:
        if args.checkpoint is not None or args.mean_action or args.verify or args.scripted is not None or \
                args.dataset:
            raise ValueError("--openpi-upstream serves no checkpoint: drop CHECKPOINT / --mean-action / --verify / "
                             "--scripted / --dataset")
        from .openpi import OpenpiUpstream, UpstreamSpec

        return OpenpiUpstream(UpstreamSpec.from_json(upstream))
    if args.scripted is not None:
        if args.checkpoint is not None or args.mean_action or args.verify or args.dataset:
            raise ValueError("--scripted serves no checkpoint: drop CHECKPOINT / --mean-action / --verify / --dataset")
        return ScriptedPolicy.from_json(args.scripted)
    if args.checkpoint is None:
        raise ValueError("give a CHECKPOINT folder (or --scripted JSON)")
    if not args.checkpoint.is_dir():
        raise FileNotFoundError(f"{args.checkpoint}: not a checkpoint folder")
    dataset = args.dataset
    if args.mean_action:
        return MeanActionPolicy.from_checkpoint(args.checkpoint, verify=args.verify, dataset=dataset)
    # refusals (of the folder, of --dataset) before torch is imported (not after)
    ck = read_checkpoint(args.checkpoint, verify=args.verify).serving(dataset)
    from ..policies.runtime import Policy  # torch and transformers (~2 s, ~200 MB): only to serve a model

    return Policy.from_checkpoint(ck, device=args.device, seed=args.seed,
                                  cuda_graphs=not args.no_cuda_graphs, verify=args.verify, dataset=dataset)


def limit_malloc_arenas(n: int = MALLOC_ARENAS) -> bool:
    """Cap this process's glibc malloc arenas at ``n`` (what ``MALLOC_ARENA_MAX`` does; the environment variable,
    when set, wins). Each request thread that decodes images would otherwise get an arena of its own, and under
    varied traffic their fragmentation grows RSS by hundreds of MB that is never returned. Called before any
    request thread exists. Whether it took effect; False off glibc."""
    if "MALLOC_ARENA_MAX" in os.environ:
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(M_ARENA_MAX, n))


def declared_openpi_map(checkpoint: Path | None) -> dict[str, str]:
    """A checkpoint's ``inference.openpi_map`` as its exp.json saved it ({} for none, or for a checkpoint saved
    before the field existed); ValueError naming the file when it is not a map of strings."""
    if checkpoint is None:
        return {}
    inference = read_json_file(checkpoint, EXP_FILE).get("config", {}).get("inference", {})
    declared = inference.get("openpi_map", {}) if isinstance(inference, dict) else {}
    where = f"{checkpoint / EXP_FILE}: config.inference.openpi_map"
    return InferenceConfig(openpi_map=coerce(dict[str, str], declared, where)).openpi_map


def _openpi_keys(args: argparse.Namespace, policy: Servable) -> dict[str, str] | None:
    """The openpi keys the policy is served under (None without --protocol openpi)."""
    if args.protocol != "openpi":
        if args.openpi_map or args.http_port is not None:
            raise ValueError("--openpi-map and --http-port go with --protocol openpi")
        return None
    from .openpi import parse_key_map, resolve_keys

    override = parse_key_map(args.openpi_map)
    declared = declared_openpi_map(args.checkpoint if args.scripted is None else None)
    return resolve_keys(policy.info(), declared, override)


def _serve(args: argparse.Namespace) -> int:
    limit_malloc_arenas()
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s")
    if not args.verbose:  # the websockets library's line per connection and handshake
        logging.getLogger("dexvla.serve.openpi.websockets").setLevel(logging.WARNING)
    try:
        if args.protocol == "openpi" and args.openpi_map:
            from .openpi import parse_key_map

            parse_key_map(args.openpi_map)  # the form of the flags, before anything is loaded
        policy = load_servable(args)
        keys = _openpi_keys(args, policy)
    except (CheckpointError, DexdataError, ValueError, FileNotFoundError, KeyError,
            ConnectionError) as e:  # a refused checkpoint, mapping or upstream
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"error: {msg}", file=sys.stderr)
        return 2
    http_port = args.port
    if keys is not None:
        http_port = args.http_port if args.http_port is not None else args.port + 1 if args.port else 0
    try:
        cfg = ServeConfig(host=args.host, port=http_port, token=args.token, threads=args.threads,
                          max_connections=args.max_connections, max_batch=args.max_batch,
                          batch_wait_ms=args.batch_wait_ms, idle_timeout_s=args.idle_timeout_s,
                          request_timeout_s=args.request_timeout_s,
                          limits=Limits(max_request_bytes=int(args.max_request_mb * 2**20),
                                        max_image_pixels=args.max_image_pixels))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        server = PolicyServer(policy, cfg)
    except OSError as e:
        print(f"error: cannot bind {args.host}:{http_port}: {e.strerror or e}", file=sys.stderr)
        return 2
    show_health = getattr(policy, "show_health", None)  # an openpi upstream: /healthz says whether it answers
    if callable(show_health):
        show_health(server.app)
    openpi = None
    if keys is not None:
        from .openpi import OpenpiServer

        try:
            openpi = OpenpiServer(server.app, keys, host=args.host, port=args.port, token=args.token,
                                  threads=args.threads).start()
        except OSError as e:
            server.close()
            print(f"error: cannot bind {args.host}:{args.port}: {e.strerror or e}", file=sys.stderr)
            return 2
        openpi.show_in_info()
    print(server.serving_line, flush=True)
    if openpi is not None:
        print(openpi.serving_line, flush=True)
    try:
        server.serve_forever()
    finally:
        if openpi is not None:
            openpi.stop()
        close = getattr(policy, "close", None)  # an upstream's connection
        if callable(close):
            close()
    return 0
