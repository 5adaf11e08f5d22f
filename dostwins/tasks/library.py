"""The shipped tasks: pick_cube, stack_cube, fruits_in_basket, set_plates, push_buttons, aloha_transfer_cube."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .base import Task, register_task
from .expert import Expert, grasp_yaw, top_down, world_to_base

if TYPE_CHECKING:
    from ..env import TwinEnv

COLORS = {"red": (0.85, 0.15, 0.15, 1.0), "green": (0.15, 0.7, 0.2, 1.0), "blue": (0.15, 0.3, 0.85, 1.0),
          "yellow": (0.9, 0.75, 0.1, 1.0)}


def _paint(env: TwinEnv, name: str, rgba) -> None:
    env.model.geom_rgba[env.scene.objects[name].geoms] = rgba


def _pick(ex: Expert, env: TwinEnv, name: str, arm: int = 0, above: float = 0.10, lift: float = 0.12,
          symmetry: float | None = math.pi / 2, grasp_dz: float = 0.008) -> None:
    """Above the object, down to it, close, lift: poses computed when each segment starts.
    ``symmetry`` None: round objects, grasped at the home yaw."""

    def at(dz: float):
        def f(env: TwinEnv):
            pos, quat = env.scene.object_pose(env.data, name)
            yaw = grasp_yaw(env, arm, quat, symmetry) if symmetry else 0.0
            p = world_to_base(env, pos) + [0, 0, dz + grasp_dz]
            return _only(env, arm, (p, top_down(env, arm, yaw)))
        return f

    ex.move(at(above), grips=ex.with_grip(arm, 1.0), speed=0.3)
    ex.move(at(0.0), grips=ex.with_grip(arm, 1.0), speed=0.12, hold=1)
    ex.grip(ex.with_grip(arm, 0.0), steps=5)
    ex.move(lambda env: _only(env, arm, _lifted_pose(env, arm, lift)), grips=ex.with_grip(arm, 0.0), speed=0.2)


def _lifted_pose(env: TwinEnv, arm: int, dz: float):
    p, q = env.scene.binding.ee_pose(env.data, arm)
    return p + [0, 0, dz], q


def _only(env: TwinEnv, arm: int, pose):
    out = [None] * len(env.scene.binding.arms)
    out[arm] = pose
    return out


def _place(ex: Expert, env: TwinEnv, held: str, target_world, arm: int = 0, above: float = 0.10,
           release_dz: float = 0.0, yaw: float | None = None, speed: float = 0.2) -> None:
    """Carry the held object so that its centre comes above ``target_world`` (world xyz, or a function of
    the env), lower it there, release. The tool moves by where the object sits in the grasp, not by
    where the tool is, so an off-centre grasp still lands the object on target."""

    def at(dz: float):
        def f(env: TwinEnv):
            tw = target_world(env) if callable(target_world) else np.asarray(target_world, dtype=np.float64)
            b = env.scene.binding
            p_tcp, q_tcp = b.ee_pose(env.data, arm)
            offset = world_to_base(env, env.scene.object_pose(env.data, held)[0]) - p_tcp
            q = q_tcp if yaw is None else top_down(env, arm, yaw)
            return _only(env, arm, (world_to_base(env, tw) - offset + [0, 0, dz + release_dz], q))
        return f

    ex.move(at(above), grips=ex.with_grip(arm, 0.0), speed=speed)
    ex.move(at(0.0), grips=ex.with_grip(arm, 0.0), speed=0.1, hold=2)
    ex.grip(ex.with_grip(arm, 1.0), steps=4)
    ex.move(lambda env: _only(env, arm, _lifted_pose(env, arm, above)), grips=ex.with_grip(arm, 1.0), speed=0.25)


def _tcp_dist(env: TwinEnv, name: str, arm: int = 0) -> float:
    b = env.scene.binding
    return float(np.linalg.norm(env.data.site_xpos[b.arms[arm].site] - env.scene.object_pose(env.data, name)[0]))


# ---------------------------------------------------------------------------------------------- pick_cube
@register_task
class PickCube(Task):
    id = "pick_cube"
    scene = "pick_cube.toml"
    description = "pick up the cube and lift it"
    horizon = 80
    prompts = ("pick up the {color} cube", "lift the {color} cube", "grab the {color} cube and lift it up")

    def reset(self, env, rng):
        super().reset(env, rng)
        color = list(COLORS)[int(rng.integers(len(COLORS)))]
        _paint(env, "cube", COLORS[color])
        self.vars = {"color": color}

    def success(self, env) -> bool:
        return self.lifted(env, "cube", 0.05)

    def progress(self, env):
        return {"reached": float(_tcp_dist(env, "cube") < 0.03), "lifted_1cm": float(self.lifted(env, "cube", 0.01)),
                "lifted": float(self.success(env))}

    def expert(self, env) -> Expert:
        ex = Expert(env)
        _pick(ex, env, "cube", lift=0.15)
        return ex


# ---------------------------------------------------------------------------------------------- stack_cube
@register_task
class StackCube(Task):
    id = "stack_cube"
    scene = "stack_cube.toml"
    description = "stack one cube on the other"
    horizon = 110
    prompts = ("stack the {top} cube on the {bottom} cube", "put the {top} cube on top of the {bottom} cube",
               "place the {top} cube onto the {bottom} one")

    def reset(self, env, rng):
        super().reset(env, rng)
        top, bottom = (str(c) for c in rng.choice(list(COLORS), size=2, replace=False))
        _paint(env, "cube_a", COLORS[top])
        _paint(env, "cube_b", COLORS[bottom])
        self.vars = {"top": top, "bottom": bottom}

    def _stacked(self, env) -> bool:
        a, _ = env.scene.object_pose(env.data, "cube_a")
        b, _ = env.scene.object_pose(env.data, "cube_b")
        return bool(np.linalg.norm(a[:2] - b[:2]) < 0.02 and 0.03 < a[2] - b[2] < 0.05)

    def success(self, env) -> bool:
        # on top and resting there: the robot no longer touches it
        return self._stacked(env) and not env.scene.held(env.data, "cube_a")

    def progress(self, env):
        return {"lifted": float(self.lifted(env, "cube_a", 0.03) or self._stacked(env)),
                "stacked": float(self._stacked(env)), "released": float(self.success(env))}

    def expert(self, env) -> Expert:
        ex = Expert(env)
        _pick(ex, env, "cube_a", lift=0.12)
        _place(ex, env, "cube_a", lambda env: env.scene.object_pose(env.data, "cube_b")[0] + [0, 0, 0.042],
               above=0.06, release_dz=0.004)
        return ex


# ---------------------------------------------------------------------------------------------- fruits_in_basket
@register_task
class FruitsInBasket(Task):
    id = "fruits_in_basket"
    scene = "fruits_in_basket.toml"
    description = "put the apple, the lemon and the pear into the basket"
    horizon = 300
    prompts = ("put the fruits in the basket", "arrange the fruits in the basket", "place all the fruit into the basket")
    FRUITS = ("apple", "lemon", "pear")
    INNER = 0.075  # half-size of the basket's inside

    def _in_basket(self, env, name: str) -> bool:
        b = env.data.xpos[env.scene.objects["basket"].body]
        p, _ = env.scene.object_pose(env.data, name)
        return bool(np.all(np.abs(p[:2] - b[:2]) < self.INNER) and p[2] < b[2] + 0.07)

    def success(self, env) -> bool:
        return all(self._in_basket(env, f) and not env.scene.held(env.data, f) for f in self.FRUITS)

    def progress(self, env):
        inside = [self._in_basket(env, f) for f in self.FRUITS]
        return {"in_basket": float(np.mean(inside)), **{f"{f}_in": float(i) for f, i in zip(self.FRUITS, inside)}}

    def expert(self, env) -> Expert:
        ex = Expert(env)
        spots = {"apple": (-0.035, -0.035), "lemon": (0.035, -0.035), "pear": (0.0, 0.035)}
        # pinch round fruit at its widest: a squeeze above or below the equator pushes it out of the fingers
        widest = {"apple": -0.005, "lemon": -0.004, "pear": -0.01}
        for fruit in self.FRUITS:
            _pick(ex, env, fruit, symmetry=math.pi if fruit == "lemon" else None, grasp_dz=widest[fruit], lift=0.14)
            dx, dy = spots[fruit]
            _place(ex, env, fruit, lambda env, dx=dx, dy=dy: env.data.xpos[env.scene.objects["basket"].body]
                   + [dx, dy, 0.045], above=0.10)
        return ex
