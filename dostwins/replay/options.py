"""What a replay is asked to do (:class:`ReplayOptions`) and when a step counts as diverged (:class:`Thresholds`):
the one source of the defaults the ``dostwins replay`` command shows."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..scene.spec import RENDER_MODES

MODES = ("actions", "states")


@dataclass(frozen=True)
class Thresholds:
    """Errors beyond which a step counts as diverged (the report's ``first_exceed``)."""

    joint_rad: float = 0.05  # any arm joint (about 2.9 degrees)
    ee_pos_mm: float = 10.0  # tool centre point position
    ee_rot_deg: float = 5.0  # tool orientation
    gripper: float = 0.1  # gripper opening (0 closed .. 1 open)
    object_mm: float = 20.0  # object position (where the recording has object poses)

    def __post_init__(self) -> None:
        for name in ("joint_rad", "ee_pos_mm", "ee_rot_deg", "gripper", "object_mm"):
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"threshold {name} must be > 0, got {v}")


@dataclass(frozen=True)
class ReplayOptions:
    mode: str = "actions"  # actions: open loop from the first state | states: at every recorded state
    scene: str | None = None  # a scene file (name under assets/scenes/ or a path); None: the recording's
    calibration: tuple[str, ...] = ()  # controller calibration file(s) replacing the scene's
    render_mode: str | None = None  # mesh | splat | hybrid for every camera; None: as recorded, else the scene's
    render: bool = True  # render and compare frames (False: motion only)
    video: bool = True  # write replay.mp4 (recorded | twin | difference per camera)
    html: bool = True  # write report.html
    rrd: Path | None = None  # write a rerun recording here
    thresholds: Thresholds = field(default_factory=Thresholds)
    worst_frames: int = 3  # per camera, shown in report.html

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.render_mode is not None and self.render_mode not in RENDER_MODES:
            raise ValueError(f"render mode must be one of {', '.join(RENDER_MODES)}, got {self.render_mode!r}")
        if self.worst_frames < 0:
            raise ValueError(f"worst_frames must be >= 0, got {self.worst_frames}")
