#!/usr/bin/env bash
# A separate virtual environment with LeRobot 0.4.4 (the peer of bench/dexdata_loader.py).
# LeRobot pins torch<2.11, so it cannot share .venv; pip pulls a CUDA build of torch 2.10 (~4 GB, ~8 GB
# installed). Its default video backend, torchcodec, needs FFmpeg's shared libraries from Debian.
# Prints the venv's python on stdout. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${LEROBOT_VENV:-.bench/lerobot-venv}
if [[ ! -x "$VENV/bin/python" ]] || ! "$VENV/bin/python" -c "import lerobot" 2>/dev/null; then
    mkdir -p "$(dirname "$VENV")"
    python3 -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check lerobot==0.4.4 >&2
fi
if ! ldconfig -p | grep -q "libavutil.so.57"; then
    if command -v apt-get >/dev/null && [[ $(id -u) == 0 ]]; then
        apt-get update -qq >&2 && apt-get install -y -qq --no-install-recommends libavutil57 libavcodec59 \
            libavformat59 libavdevice59 libavfilter8 libswscale6 libswresample4 >&2
    else
        echo "lerobot_env: FFmpeg 5 libraries missing; LeRobot's torchcodec backend will not load" >&2
    fi
fi
echo "$VENV/bin/python"
