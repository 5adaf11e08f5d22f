"""``dexvla serve`` (the real CLI, in a child process) on real checkpoints it must refuse: every refusal is exit 2
with one line naming the file, before anything of the checkpoint is loaded; nothing of it is ever executed or
unpickled, and nothing is asked on the terminal. The checkpoint is a real one from the real trainer."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

from ...checkpoints import copy_checkpoint, edit_json, flip_last_byte
from ..train.test_checkpoint_load import pickled_llm_folder, plant_custom_code

# `python -m dexvla`, with an audit hook that records every opening of a pickled-weights file
WATCHED = """
import os, runpy, sys
def hook(event, args):
    if event == "open" and isinstance(args[0], (str, bytes)) and os.fsdecode(args[0]).endswith(".bin"):
        with open(os.environ["OPENED_LOG"], "a") as f:
            f.write(os.fsdecode(args[0]) + "\\n")
sys.addaudithook(hook)
sys.argv = ["dexvla", *sys.argv[1:]]
runpy.run_module("dexvla", run_name="__main__", alter_sys=True)
"""


def serve(*args: str, stdin: str = "", env: dict | None = None, watched: bool = False,
          timeout: float = 240.0) -> tuple[int | None, str]:
    """Run ``dexvla serve --port 0 ARGS`` until it exits or serves (then it is stopped): (its exit status, None if
    it served; its stderr). ``stdin`` is a pipe (not a terminal) that gets ``stdin`` and is closed."""
    entry = ["-c", WATCHED] if watched else ["-m", "dexvla"]
    proc = subprocess.Popen([sys.executable, *entry, "serve", "--port", "0", "--device", "cpu", *args],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})
    first: list[str] = []
    reader = threading.Thread(target=lambda: first.append(proc.stdout.readline()), daemon=True)
    try:
        proc.stdin.write(stdin)
        proc.stdin.close()
        proc.stdin = None  # closed: communicate() below must not flush it
        reader.start()
        reader.join(timeout)
        served = bool(first) and first[0].startswith("serving ")
        if served or not first:
            proc.kill()
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    assert first, f"dexvla serve neither served nor exited within {timeout:.0f} s: {err}"
    return (None if served else proc.returncode), err


def refusal(err: str) -> str:
    """The one error line of a refusal (and nothing else of note on stderr)."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error: "), err
    assert "Traceback" not in err and "a bug" not in err, err
    return lines[-1]


def test_custom_code_is_refused_without_a_prompt_and_never_runs(tiny_checkpoint, tmp_path):
    marker = tmp_path / "ran"
    folder = copy_checkpoint(tiny_checkpoint, tmp_path / "ckpt")
    plant_custom_code(folder, marker)
    # "y" on a pipe: what would run the planted code if anything asked whether to
    code, err = serve(str(folder), stdin="y\n", env={"HF_MODULES_CACHE": str(tmp_path / "hf_modules")})
    assert code == 2, err
    line = refusal(err)
    assert line == (f"error: {folder / 'tokenizer_config.json'}: names custom code (auto_map); dexvla never runs a "
                    f"checkpoint's or a model folder's Python: refused")
    assert "[y/N]" not in err and not marker.exists()


def test_weights_only_a_pickle_holds_are_refused_unopened(tiny_checkpoint, tmp_path):
    marker, opened = tmp_path / "unpickled", tmp_path / "opened.log"
    arch = json.loads((tiny_checkpoint / "config.json").read_text())["architecture"]["llm"]
    hf = pickled_llm_folder(tmp_path / "hf_llm", arch, marker)
    folder = copy_checkpoint(tiny_checkpoint, tmp_path / "ckpt")

    def name_the_folder(d):  # a config whose LLM weights come from the folder (no recorded architecture)
        del d["architecture"]
        d["model"]["vlm"]["llm"] = str(hf)

    edit_json(folder, "config.json", name_the_folder)
    code, err = serve(str(folder), watched=True, env={"OPENED_LOG": str(opened)})
    assert code == 2, err
    assert refusal(err).startswith(f"error: {hf}: no safetensors weights (model.safetensors or "
                                   f"model.safetensors.index.json); it holds pytorch_model.bin")
    assert not opened.exists(), opened.read_text()  # torch.load never saw it: the file was not even opened
    assert not marker.exists()


def test_dims_that_disagree_with_the_norm_stats_are_refused(tiny_checkpoint, tmp_path):
    folder = copy_checkpoint(tiny_checkpoint, tmp_path / "ckpt")
    edit_json(folder, "exp.json", lambda d: d["dataset"].update(state_dim=6))
    code, err = serve(str(folder))
    assert code == 2, err
    assert refusal(err) == (f"error: {folder / 'exp.json'}: dataset.state_dim is 6, but {folder / 'norm_stats.json'} "
                            f"holds state statistics of 7 dims: the two files do not belong together")


def test_damaged_files_are_refused_and_verify_checks_every_byte(tiny_checkpoint, tmp_path):
    truncated = copy_checkpoint(tiny_checkpoint, tmp_path / "truncated")
    weights = truncated / "model.safetensors"
    size = weights.stat().st_size
    os.truncate(weights, size - 1000)
    code, err = serve(str(truncated))
    assert code == 2, err
    assert refusal(err) == (f"error: {weights}: {size - 1000} bytes, manifest.json records {size} (truncated: the "
                            f"file is damaged)")

    flipped = copy_checkpoint(tiny_checkpoint, tmp_path / "flipped")
    flip_last_byte(flipped / "model.safetensors")
    code, err = serve(str(flipped))
    assert code is None, err  # the sizes are right: served
    code, err = serve(str(flipped), "--verify")
    assert code == 2, err
    assert refusal(err).startswith(f"error: {flipped / 'model.safetensors'}: sha256 ")
    assert "differs from" in err and "manifest.json records (the file is damaged)" in err

    old = copy_checkpoint(tiny_checkpoint, tmp_path / "old")
    (old / "manifest.json").unlink()  # saved before checkpoints recorded a manifest
    code, err = serve(str(old), "--mean-action")
    assert code is None and f"{old}: no manifest.json" in err, err  # served, not silently
    code, err = serve(str(old), "--verify")
    assert code == 2 and "manifest.json: missing, so the checkpoint cannot be verified" in refusal(err), err
