"""DOS-Twins: a Real2Sim digital-twin simulator for evaluating robot policies."""

import os
from importlib.metadata import PackageNotFoundError, version as _version

# MuJoCo picks its OpenGL platform when it is first imported; off-screen EGL works on headless machines
# (Mesa's llvmpipe on CPUs, the driver on GPUs). Set MUJOCO_GL yourself (osmesa, glfw) to choose another.
os.environ.setdefault("MUJOCO_GL", "egl")

try:
    __version__ = _version("dostwins-dexvla")  # the one distribution both packages ship in
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"
