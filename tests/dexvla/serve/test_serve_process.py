"""``dexvla serve`` as a process (the real command line, in a child): it says ``serving ... on URL`` once, on stdout,
and a server that runs no model (``--scripted``, ``--mean-action``) loads neither torch nor transformers."""

from __future__ import annotations

import signal
import subprocess
import sys

from dexvla.serve.client import PolicyClient

# `python -m dexvla`, reporting at exit which of the heavy packages the process had loaded
PROBE = """
import atexit, runpy, sys
atexit.register(lambda: print("heavy:", sorted(m for m in ("torch", "transformers") if m in sys.modules),
                              file=sys.stderr, flush=True))
sys.argv = ["dexvla", *sys.argv[1:]]
runpy.run_module("dexvla", run_name="__main__", alter_sys=True)
"""


def serve_then_stop(*args: str) -> tuple[str, str]:
    """Start ``dexvla serve --port 0 ARGS``, wait until it serves (and answers), SIGTERM it: (its stdout, stderr)."""
    proc = subprocess.Popen([sys.executable, "-c", PROBE, "serve", "--port", "0", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()
        if first.startswith("serving "):
            assert PolicyClient(first.split(" on ")[-1].strip()).health()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    assert first.startswith("serving "), first + err
    return first + out, err


def test_the_serving_line_is_said_once():
    out, err = serve_then_stop("--scripted", '{"horizon": 2}')
    assert [line for line in out.splitlines() if "serving" in line] == [out.splitlines()[0]]
    assert out.startswith("serving scripted (scripted) on http://127.0.0.1:")
    assert "serving" not in err, err


def test_a_server_without_a_model_loads_no_torch(tiny_checkpoint):
    _, err = serve_then_stop("--scripted", '{"state_dim": 7}')
    assert "heavy: []" in err, err
    out, err = serve_then_stop(str(tiny_checkpoint), "--mean-action")
    assert out.startswith("serving mean_action (mean action of checkpoint-00000001)")
    assert "heavy: []" in err, err
