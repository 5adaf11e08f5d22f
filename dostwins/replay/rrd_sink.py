"""The rerun recording of a replay (``--rrd``): recorded and twin frames per step as the replay runs, then the
traces (joints, actions, states, gripper), the errors and both tool paths, all on the episode's timelines
(:mod:`dostwins.rrd` names the entities)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..rrd import Recording
from .episode import RecordedEpisode
from .report import errors
from .run import Replayed
from .setup import Twin, arm_joint_names


class ReplayRrd:
    """A sink of the replay loop writing a ``.rrd`` file."""

    def __init__(self, path: Path, rec: RecordedEpisode, twin: Twin):
        self.rec = Recording(path, f"replay {rec.name}", float(rec.meta.fps))
        self.twin = twin

    def step(self, t: int, recorded: dict[str, np.ndarray], twin: dict[str, np.ndarray]) -> None:
        self.rec.at(t)
        for cam, img in recorded.items():
            self.rec.image(f"cameras/{cam}/recorded", img)
            self.rec.image(f"cameras/{cam}/twin", twin[cam])

    def finish(self, r: Replayed) -> None:
        """Everything but the frames, once the replay has run."""
        out, env, meta = self.rec, self.twin.env, r.rec.meta
        names = arm_joint_names(env)
        if r.recorded.joints is not None and r.replayed.joints is not None:
            for k, n in enumerate(names):
                out.series(f"joints/{n}/recorded", r.recorded.joints[:, k])
                out.series(f"joints/{n}/twin", r.replayed.joints[:, k])
        for label, arr, given in (("action", r.rec.action, meta.action_names),
                                  ("state", r.rec.state, meta.state_names)):
            for k in range(arr.shape[1]):
                out.series(f"{label}/{given[k] if given else k}", arr[:, k])
        err = errors(r)
        arms = self.twin.arms
        for i, arm in enumerate(arms):
            sfx = "" if len(arms) == 1 else f"/{arm}"
            out.series(f"gripper{sfx}/recorded", r.recorded.gripper[:, i])
            out.series(f"gripper{sfx}/twin", r.replayed.gripper[:, i])
            out.series(f"errors/tool_position_mm{sfx}", err["ee_pos_mm"][:, i])
            out.series(f"errors/tool_orientation_deg{sfx}", err["ee_rot_deg"][:, i])
            out.series(f"errors/gripper{sfx}", err["gripper"][:, i])
        if "joints" in err:
            out.series("errors/joint_max_rad", np.abs(err["joints"]).max(axis=1))
        for name in r.recorded.objects:
            out.series(f"errors/objects/{name}_mm", err[f"obj_pos_mm:{name}"])
        if r.frames is not None:
            for cam in r.frames.psnr:
                out.series(f"errors/psnr_db/{cam}", np.asarray(r.frames.psnr[cam]))
                out.series(f"errors/ssim/{cam}", np.asarray(r.frames.ssim[cam]))
        b = env.scene.binding
        for i, arm in enumerate(arms):
            for label, m in (("recorded", r.recorded), ("twin", r.replayed)):
                world = np.asarray([b.base_to_world(p)[0] for p in m.ee_pos[:, i]])
                out.path3d(f"world/ee/{arm}/{label}/path", world)
                for t, p in enumerate(world):
                    out.at(t)
                    out.point(f"world/ee/{arm}/{label}", p)

    def close(self) -> None:
        self.rec.close()
