"""The virtual environment a benchmark of another project runs in: made on first use (or by the project's setup),
reused after, under ``$DOSTWINS_SIDE_DIR`` (default ``~/.cache/dostwins/side``), one folder per benchmark, its
pinned requirements and the Python version.

    python -m dostwins.external.side metaworld     # make it now; prints its python
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import subprocess
import sys
from pathlib import Path

# benchmark -> what its environment holds (pinned: an evaluation's numbers depend on the simulator's version), and
# the light client of this checkout (installed editable: the benchmark's process calls the policy server with it)
REQUIREMENTS = {"metaworld": ("metaworld==3.1.1", "packaging", "msgpack>=1.0")}
LIGHT_CLIENT = Path(__file__).resolve().parents[2] / "packages" / "dexvla-client"


def side_root() -> Path:
    return Path(os.environ.get("DOSTWINS_SIDE_DIR") or Path.home() / ".cache" / "dostwins" / "side")


def side_python(benchmark: str, progress: bool = True) -> Path:
    """The Python of ``benchmark``'s environment, made (``python -m venv`` + pip) when missing or outdated;
    RuntimeError with pip's last lines when it cannot be made. Concurrent callers wait for one another."""
    if benchmark not in REQUIREMENTS:
        raise KeyError(f"no side environment {benchmark!r}; known: {', '.join(sorted(REQUIREMENTS))}")
    if not (LIGHT_CLIENT / "pyproject.toml").exists():
        raise RuntimeError(f"{benchmark} environment: the light client is not at {LIGHT_CLIENT} (a checkout of this "
                           f"repository holds it in packages/dexvla-client)")
    reqs = (*REQUIREMENTS[benchmark], "-e", str(LIGHT_CLIENT))
    tag = hashlib.sha256("\n".join(reqs).encode()).hexdigest()[:10]
    folder = side_root() / f"{benchmark}-py{sys.version_info.major}{sys.version_info.minor}-{tag}"
    python = folder / "bin" / "python"
    ready = folder / ".ready"
    if ready.exists():
        return python
    folder.parent.mkdir(parents=True, exist_ok=True)
    with open(folder.parent / f".{folder.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if ready.exists():
            return python
        if progress:
            print(f"setting up the {benchmark} environment in {folder} ({', '.join(reqs)}; once)", file=sys.stderr)
        for cmd in ([sys.executable, "-m", "venv", "--clear", str(folder)],
                    [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", *reqs]):
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                tail = (r.stderr or r.stdout).strip().splitlines()[-3:]
                raise RuntimeError(f"{benchmark} environment: `{' '.join(cmd[:4])} ...` failed: {' / '.join(tail)}")
        ready.write_text("\n".join(reqs) + "\n")
    return python


if __name__ == "__main__":
    for name in sys.argv[1:] or sorted(REQUIREMENTS):
        print(side_python(name))
