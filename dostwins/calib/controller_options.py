"""What ``dostwins calibrate controller`` fits and how: :class:`ControllerCalibConfig` and :data:`FIT_FIELDS`, apart
from the fit (no MuJoCo, no ``mujoco.sysid``), so the command's parser reads its defaults without loading them."""

from __future__ import annotations

from dataclasses import dataclass

FIT_FIELDS = ("kp", "kv", "damping", "armature", "frictionloss", "delay")  # what a calibration can fit


@dataclass(frozen=True)
class ControllerCalibConfig:
    robot: str
    scene: str | None = None  # the cell's scene (name under assets/scenes/ or a path); None: a bare table
    fit: tuple[str, ...] = FIT_FIELDS  # what to fit (kp, kv, damping, armature, frictionloss, delay)
    holdout: float = 0.25  # fraction of the segments held out of the fit (evaluation only)
    seed: int = 0  # which segments are held out
    segment_s: float = 5.0  # logs are cut into segments this long, each replayed from its measured state
    max_iters: int = 40  # solver iterations of the main fit
    max_delay_s: float = 0.2  # the longest delay considered
    joints: tuple[str, ...] | None = None  # arm joints (and "gripper") whose parameters are fitted; None: all
    threads: int | None = None  # replay threads; None: one per core

    def __post_init__(self) -> None:
        if not 0 <= self.holdout < 1:
            raise ValueError(f"--holdout must be in [0, 1), got {self.holdout}")
        if not self.segment_s > 0:
            raise ValueError(f"--segment must be > 0 s, got {self.segment_s}")
        if not 0 < self.max_delay_s < 1:
            raise ValueError(f"--max-delay must be in (0, 1) s, got {self.max_delay_s}")
        if self.max_iters < 1:
            raise ValueError(f"--max-iters must be >= 1, got {self.max_iters}")
        unknown = [f for f in self.fit if f not in FIT_FIELDS]
        if unknown or not self.fit:
            raise ValueError(f"--fit: unknown {', '.join(unknown) or 'nothing'} (fields: {', '.join(FIT_FIELDS)})")
