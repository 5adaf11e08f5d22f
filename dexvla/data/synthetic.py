"""Procedural pick-and-place episodes, for the demo, the tests and the benchmarks of the data layer.

A gripper (7-D state: x, y, z, roll, pitch, yaw, gripper) moves over a textured table to a cube,
closes, carries it to a goal and opens. Two views are drawn with numpy: ``cam_high`` looks down on the
table (with an optional depth view), ``cam_wrist`` follows the gripper. The images are smooth,
structured scenes (not noise), so they compress the way camera footage does. Everything is seeded.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from .imagesize import ImageSize
from .meta import CameraSpec, DatasetMeta, VideoSettings
from .writer import DexdataWriter

STATE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
PROMPTS = ["pick up the {c} cube and put it on the mark", "move the {c} cube to the goal", "place the {c} cube"]
COLOURS = {"red": (220, 40, 40), "green": (40, 190, 60), "blue": (50, 80, 220), "yellow": (230, 200, 30)}
TABLE_Z = 0.0
CAM_HEIGHT = 1.0  # the overhead camera's height above the table, metres


def synthetic_meta(size: ImageSize = ImageSize(224, 224), depth: bool = False, fps: float = 10.0,
                   video: VideoSettings | None = None) -> DatasetMeta:
    size = ImageSize(*size)  # a plain (height, width) pair too
    h, w = size.height, size.width
    return DatasetMeta(
        fps=fps, robot="synthetic_gripper",
        cameras=[CameraSpec("cam_high", h, w, depth=depth), CameraSpec("cam_wrist", h, w)],
        state_names=list(STATE_NAMES), action_names=list(STATE_NAMES), non_delta_dims=[6], periodic_dims=[5],
        video=video or VideoSettings(), extra={"generator": "dexvla.data.synthetic"})


def _waypoints(rng: np.random.Generator) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    start = np.array([*rng.uniform(-0.3, 0.3, 2), 0.3, 0, 0, rng.uniform(-math.pi, math.pi), 1.0])
    cube = rng.uniform(-0.3, 0.3, 2)
    goal = rng.uniform(-0.3, 0.3, 2)
    yaw_pick = rng.uniform(-math.pi, math.pi)
    yaw_place = rng.uniform(-math.pi, math.pi)
    above = lambda xy, yaw, g: np.array([xy[0], xy[1], 0.15, 0, 0, yaw, g])  # noqa: E731
    down = lambda xy, yaw, g: np.array([xy[0], xy[1], 0.03, 0, 0, yaw, g])  # noqa: E731
    wps = [start, above(cube, yaw_pick, 1), down(cube, yaw_pick, 1), down(cube, yaw_pick, 0),
           above(cube, yaw_pick, 0), above(goal, yaw_place, 0), down(goal, yaw_place, 0), down(goal, yaw_place, 1),
           above(goal, yaw_place, 1)]
    return wps, cube, goal


def _trajectory(wps: list[np.ndarray], length: int, rng: np.random.Generator) -> np.ndarray:
    """Smooth interpolation through waypoints (yaw along the short way round), with a little noise."""
    seg = np.array([max(np.linalg.norm(b[:3] - a[:3]), 0.02) for a, b in zip(wps, wps[1:])])
    t_knots = np.concatenate([[0], np.cumsum(seg)]) / seg.sum()
    ts = np.linspace(0, 1, length)
    out = np.empty((length, 7))
    for i, t in enumerate(ts):
        k = min(int(np.searchsorted(t_knots, t, side="right") - 1), len(wps) - 2)
        u = (t - t_knots[k]) / (t_knots[k + 1] - t_knots[k])
        u = u * u * (3 - 2 * u)  # ease in/out
        a, b = wps[k], wps[k + 1]
        out[i] = a + (b - a) * u
        dyaw = (b[5] - a[5] + math.pi) % (2 * math.pi) - math.pi
        out[i, 5] = (a[5] + dyaw * u + math.pi) % (2 * math.pi) - math.pi
        out[i, 6] = b[6] if u > 0.5 else a[6]
    out[:, :3] += rng.normal(0, 0.002, (length, 3))
    return out


class _Painter:
    def __init__(self, h: int, w: int, rng: np.random.Generator):
        self.h, self.w = h, w
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        self.yy, self.xx = yy, xx
        base = np.array(rng.uniform(90, 170, 3), dtype=np.float32)
        grain = (np.sin(xx / rng.uniform(3, 7)) * np.cos(yy / rng.uniform(4, 9)) * 12)[..., None]
        grid = (((xx.astype(int) // 28 + yy.astype(int) // 28) % 2) * 10)[..., None]
        self.table = np.clip(base + grain + grid, 0, 255)

    def to_px(self, xy: np.ndarray, scale: float, centre: np.ndarray) -> tuple[float, float]:
        return ((xy[0] - centre[0]) * scale + 0.5) * self.w, ((xy[1] - centre[1]) * scale + 0.5) * self.h

    def draw(self, cube_xy: np.ndarray, cube_z: float, goal_xy: np.ndarray, colour: tuple, state: np.ndarray,
             scale: float, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        img = self.table.copy()
        depth = np.full((self.h, self.w), CAM_HEIGHT - TABLE_Z, dtype=np.float32)
        gx, gy = self.to_px(goal_xy, scale, centre)
        ring = np.abs(np.hypot(self.xx - gx, self.yy - gy) - 0.05 * scale * self.w) < 0.006 * scale * self.w + 0.8
        img[ring] = (250, 250, 250)
        cx, cy = self.to_px(cube_xy, scale, centre)
        half = 0.025 * scale * self.w * (1 + cube_z)
        cube = (np.abs(self.xx - cx) < half) & (np.abs(self.yy - cy) < half)
        shade = 1.0 - 0.25 * ((self.xx - cx + half) / (2 * half + 1e-6))
        img[cube] = np.asarray(colour, dtype=np.float32) * shade[cube][:, None]
        depth[cube] = CAM_HEIGHT - (cube_z + 0.05)
        px, py = self.to_px(state[:2], scale, centre)
        r = 0.03 * scale * self.w * (1 + state[2])
        yaw = state[5]
        dx, dy = self.xx - px, self.yy - py
        along = dx * math.cos(yaw) + dy * math.sin(yaw)
        across = -dx * math.sin(yaw) + dy * math.cos(yaw)
        opening = r * (0.4 + 0.6 * state[6])
        finger = (np.abs(along) < r * 0.35) & (np.abs(np.abs(across) - opening) < r * 0.18)
        palm = (np.abs(along + r * 0.45) < r * 0.15) & (np.abs(across) < opening + r * 0.18)
        body = finger | palm
        img[body] = (35, 35, 40)
        depth[body] = CAM_HEIGHT - state[2]
        return np.clip(img, 0, 255).astype(np.uint8), depth


def synthetic_episode(rng: np.random.Generator, length: int, size: ImageSize = ImageSize(224, 224)
                      ) -> Iterator[dict]:
    """Frames of one episode: {"images": {...}, "depths": {"cam_high": ...}, "state": float[7], "prompt"}."""
    wps, cube, goal = _waypoints(rng)
    traj = _trajectory(wps, length, rng)
    cname = list(COLOURS)[int(rng.integers(len(COLOURS)))]
    prompt = PROMPTS[int(rng.integers(len(PROMPTS)))].format(c=cname)
    size = ImageSize(*size)
    painter = _Painter(size.height, size.width, rng)
    held = False
    cube_xy, cube_z = cube.copy(), 0.0
    for s in traj:
        if not held and s[6] < 0.5 and np.linalg.norm(s[:2] - cube_xy) < 0.03 and s[2] < 0.06:
            held = True
        if held and s[6] >= 0.5:
            held = False
            cube_z = 0.0
        if held:
            cube_xy, cube_z = s[:2].copy(), max(s[2] - 0.03, 0.0)
        high, depth = painter.draw(cube_xy, cube_z, goal, COLOURS[cname], s, 1.4, np.zeros(2))
        wrist, _ = painter.draw(cube_xy, cube_z, goal, COLOURS[cname], s, 4.0, s[:2])
        yield {"images": {"cam_high": high, "cam_wrist": wrist}, "depths": {"cam_high": depth},
               "state": s.astype(np.float32), "prompt": prompt}


def write_synthetic(root: str | Path, episodes: int = 8, length: int = 60, seed: int = 0,
                    size: ImageSize = ImageSize(224, 224), depth: bool = False, store_actions: bool = False,
                    video: VideoSettings | None = None, progress: bool = True) -> Path:
    """Write ``episodes`` procedural episodes of ``length`` frames into a new dataset at ``root``.

    With ``store_actions`` each frame stores a commanded action (the next state plus a small tracking
    offset) instead of relying on the next-state rule."""
    root = Path(root)
    meta = synthetic_meta(size, depth, video=video)
    rng = np.random.default_rng(seed)
    with DexdataWriter(root, meta) as w:
        for e in tqdm(range(episodes), desc="episodes", unit="ep", disable=not progress, leave=False):
            ep_rng = np.random.default_rng([seed, e])
            frames = list(synthetic_episode(ep_rng, length, size)) if store_actions else None
            with w.episode(meta={"seed": [seed, e]}) as ep:
                it = frames if frames is not None else synthetic_episode(ep_rng, length, size)
                for t, fr in enumerate(it):
                    action = None
                    if frames is not None:
                        nxt = frames[min(t + 1, length - 1)]["state"]
                        action = nxt + np.r_[rng.normal(0, 0.001, 6), 0].astype(np.float32)
                    ep.add_frame(images=fr["images"], state=fr["state"], action=action, prompt=fr["prompt"],
                                 depths=fr["depths"] if depth else None)
    return root
