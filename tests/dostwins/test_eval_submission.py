"""`dostwins eval` of a checkpoint folder verifies every byte of it against its manifest (the server it starts is
``dexvla serve --verify``): a corrupted submission, or one without a manifest, is refused with exit 2 and one
line naming the file. The checkpoint is a real one from the real trainer (tests/checkpoints.py)."""

from __future__ import annotations

from dostwins.cli import main as dostwins_main

from ..checkpoints import copy_checkpoint, flip_last_byte

QUICK = ["--suite", "demo", "--episodes", "1", "--max-steps", "2", "--no-video", "--workers", "1", "--device", "cpu"]


def refused(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: the policy server refused to start ("), err
    return lines[0]


def test_a_corrupted_or_unverifiable_submission_is_refused(tiny_checkpoint, tmp_path, capsys):
    flipped = copy_checkpoint(tiny_checkpoint, tmp_path / "flipped")
    flip_last_byte(flipped / "model.safetensors")  # same size: only the sha256 tells
    assert dostwins_main(["eval", str(flipped), *QUICK, "--out", str(tmp_path / "e1")]) == 2
    line = refused(capsys)
    assert f"{flipped / 'model.safetensors'}: sha256 " in line and "manifest.json records (the file is damaged)" in line

    old = copy_checkpoint(tiny_checkpoint, tmp_path / "old")
    (old / "manifest.json").unlink()
    assert dostwins_main(["eval", str(old), *QUICK, "--mean-action", "--out", str(tmp_path / "e2")]) == 2
    assert f"{old / 'manifest.json'}: missing, so the checkpoint cannot be verified" in refused(capsys)
