"""DOS-Twins: a Real2Sim digital-twin simulator for evaluating robot policies."""

import os

# MuJoCo picks its OpenGL platform when it is first imported; off-screen EGL works on headless machines
# (Mesa's llvmpipe on CPUs, the driver on GPUs). Set MUJOCO_GL yourself (osmesa, glfw) to choose another.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
