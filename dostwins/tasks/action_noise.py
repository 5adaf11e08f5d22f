"""Perturbed demonstrations: the expert's action is recorded, a noisy one is executed (noise injection, as in DART).

A policy trained on clean demonstrations sees only the states along the expert's paths; once its own small errors
take the arm off them it is in states no demonstration shows. Executing the expert's action plus temporally
correlated noise while recording the expert's action as the label puts the demonstrations into those nearby states,
each labelled with the expert's correction (the expert plans from where the tool is, so its next action leads back).

The noise is an Ornstein-Uhlenbeck process per perturbed dimension: stationary standard deviation ``sigma`` and
correlation time ``steps`` control steps (one draw per step, ``x <- a x + sqrt(1 - a^2) sigma e`` with
``a = exp(-1 / steps)``), so the offset wanders over a few steps instead of jittering from step to step, which the
position drives would filter out. It perturbs the position dims of the end-effector controllers (``x``, ``y``,
``z``, in metres) and the joint dims of the joint controller (radians); orientation and gripper commands are
executed as the expert gives them. It starts at zero and is seeded per episode, so a collection stays reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

NOISE_STREAM = 0x5EED_D157  # the noise's own random stream per episode seed (apart from the task's randomization)


@dataclass(frozen=True)
class NoiseSpec:
    """Noise added to the executed actions of a collection run."""

    sigma: float = 0.0  # stationary standard deviation, in the perturbed dims' units (metres or radians); 0: none
    steps: float = 8.0  # correlation time in control steps (OU time constant)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"NoiseSpec.sigma must be a finite number >= 0, got {self.sigma}")
        if not (math.isfinite(self.steps) and self.steps > 0):
            raise ValueError(f"NoiseSpec.steps must be a finite number > 0, got {self.steps}")

    @property
    def enabled(self) -> bool:
        return self.sigma > 0


def perturbed_dims(action_names: list[str], controller: str) -> list[int]:
    """The action dims the noise moves: tool positions for the end-effector controllers, joints for ``joint``."""
    out = []
    for i, name in enumerate(action_names):
        leaf = name.split("/")[-1]
        if leaf == "gripper":
            continue
        if controller == "joint" or leaf in ("x", "y", "z"):
            out.append(i)
    return out


class ActionNoise:
    """One episode's noise: :meth:`apply` returns the action to execute for the expert's ``action``."""

    def __init__(self, spec: NoiseSpec, dims: list[int], seed: int):
        self.spec, self.dims = spec, np.asarray(dims, dtype=np.int64)
        self.rng = np.random.default_rng([NOISE_STREAM, seed])
        self.a = math.exp(-1.0 / spec.steps)
        self.offset = np.zeros(len(dims))

    def apply(self, action: np.ndarray) -> np.ndarray:
        """``action`` with this step's offset added to the perturbed dims (a new array; float32 as actions are)."""
        s = self.spec
        self.offset = self.a * self.offset + math.sqrt(1.0 - self.a * self.a) * s.sigma * self.rng.standard_normal(
            len(self.dims))
        out = np.array(action, dtype=np.float32, copy=True)
        out[self.dims] += self.offset.astype(np.float32)
        return out
