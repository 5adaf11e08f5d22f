"""The example scripts users copy must run as shipped."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def test_dexdata_walkthrough(tmp_path):
    res = subprocess.run([sys.executable, str(EXAMPLES / "dexdata_walkthrough.py"), str(tmp_path / "ds")],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "validate: OK, 160 frames" in res.stdout and "absolute chunk: (16, 7)" in res.stdout
    assert (tmp_path / "ds" / "norm_stats.json").exists()
