"""The README's main command, end to end (slow: about 10 minutes on 2 cores): collect, train, serve,
evaluate; the trained policy must beat the mean-action baseline within 30 minutes."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

DEMO = Path(__file__).resolve().parents[2] / "examples" / "end_to_end_demo.py"


@pytest.mark.slow
def test_demo_beats_the_mean_action_baseline(tmp_path):
    t0 = time.monotonic()
    subprocess.run([sys.executable, str(DEMO), "--out", str(tmp_path / "demo")], check=True, timeout=1800)
    took = time.monotonic() - t0
    summary = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert summary["beats_baseline"], summary
    assert summary["policy"]["episodes"] == summary["mean_action"]["episodes"] == 20
    assert (tmp_path / "demo" / "eval" / "policy" / "report.html").exists()
    assert took < 1800
