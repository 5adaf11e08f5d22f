"""The shipped tasks: pick_cube, stack_cube, fruits_in_basket, set_plates, push_buttons, aloha_handover."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..robots.spec import ROBOT_PREFIX
from .base import Task, register_task
from ..geometry import axis_angle_quat, quat_mul, quat_to_mat
from .expert import Expert, Pose, grasp_yaw, top_down, world_to_base

if TYPE_CHECKING:
    from ..env import TwinEnv
    from .device_checks import DeviceCheck

COLORS = {"red": (0.85, 0.15, 0.15, 1.0), "green": (0.15, 0.7, 0.2, 1.0), "blue": (0.15, 0.3, 0.85, 1.0),
          "yellow": (0.9, 0.75, 0.1, 1.0)}


def _paint(env: TwinEnv, name: str, rgba: tuple[float, float, float, float]) -> None:
    env.model.geom_rgba[env.scene.objects[name].geoms] = rgba


def _pick(ex: Expert, env: TwinEnv, name: str, arm: int = 0, above: float = 0.10, lift: float = 0.12,
          symmetry: float | None = math.pi / 2, grasp_dz: float = 0.008) -> None:
    """Above the object, down to it, close, lift: poses computed when each segment starts.
    ``symmetry`` None: round objects, grasped at the home yaw."""

    def at(dz: float) -> Callable[[TwinEnv], list[Pose | None]]:
        def f(env: TwinEnv) -> list[Pose | None]:
            pos, quat = env.scene.object_pose(env.data, name)
            yaw = grasp_yaw(env, arm, quat, symmetry) if symmetry else 0.0
            p = world_to_base(env, pos) + [0, 0, dz + grasp_dz]
            return _only(env, arm, (p, top_down(env, arm, yaw)))
        return f

    ex.move(at(above), grips=ex.with_grip(arm, 1.0), speed=0.3)
    ex.move(at(0.0), grips=ex.with_grip(arm, 1.0), speed=0.12, hold=1)
    ex.grip(ex.with_grip(arm, 0.0), steps=5)
    ex.move(lambda env: _only(env, arm, _lifted_pose(env, arm, lift)), grips=ex.with_grip(arm, 0.0), speed=0.2)


def _lifted_pose(env: TwinEnv, arm: int, dz: float) -> Pose:
    p, q = env.scene.binding.ee_pose(env.data, arm)
    return p + [0, 0, dz], q


def _only(env: TwinEnv, arm: int, pose: Pose) -> list[Pose | None]:
    out = [None] * len(env.scene.binding.arms)
    out[arm] = pose
    return out


def _place(ex: Expert, env: TwinEnv, held: str, target_world: np.ndarray | Callable[[TwinEnv], np.ndarray],
           arm: int = 0, above: float = 0.10, release_dz: float = 0.0, yaw: float | None = None,
           speed: float = 0.2) -> None:
    """Carry the held object so that its centre comes above ``target_world`` (world xyz, or a function of
    the env), lower it there, release. The tool moves by where the object sits in the grasp, not by
    where the tool is, so an off-centre grasp still lands the object on target."""

    def at(dz: float) -> Callable[[TwinEnv], list[Pose | None]]:
        def f(env: TwinEnv) -> list[Pose | None]:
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

    def reset(self, env: TwinEnv, rng: np.random.Generator) -> None:
        super().reset(env, rng)
        color = list(COLORS)[int(rng.integers(len(COLORS)))]
        _paint(env, "cube", COLORS[color])
        self.vars = {"color": color}

    LIFT, LIFT_1CM, REACH = 0.05, 0.01, 0.03  # m: success lift, first progress lift, tool-to-cube reach

    def success(self, env: TwinEnv) -> bool:
        return self.lifted(env, "cube", self.LIFT)

    def progress(self, env: TwinEnv) -> dict[str, float]:
        return {"reached": float(_tcp_dist(env, "cube") < self.REACH),
                "lifted_1cm": float(self.lifted(env, "cube", self.LIFT_1CM)), "lifted": float(self.success(env))}

    def device_check(self, env: TwinEnv) -> DeviceCheck:
        from .device_checks import DeviceCheck, pick_cube_check

        cube = env.scene.objects["cube"]
        return DeviceCheck(pick_cube_check, (cube.body,), (env.scene.binding.arms[0].site,),
                           (cube.rest_z + self.LIFT, cube.rest_z + self.LIFT_1CM, self.REACH),
                           ("reached", "lifted_1cm", "lifted"))

    def expert(self, env: TwinEnv) -> Expert:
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

    def reset(self, env: TwinEnv, rng: np.random.Generator) -> None:
        super().reset(env, rng)
        top, bottom = (str(c) for c in rng.choice(list(COLORS), size=2, replace=False))
        _paint(env, "cube_a", COLORS[top])
        _paint(env, "cube_b", COLORS[bottom])
        self.vars = {"top": top, "bottom": bottom}

    STACK_XY, STACK_DZ, LIFT = 0.02, (0.03, 0.05), 0.03  # m: on top within, height above the bottom cube, lift

    def _stacked(self, env: TwinEnv) -> bool:
        a, _ = env.scene.object_pose(env.data, "cube_a")
        b, _ = env.scene.object_pose(env.data, "cube_b")
        lo, hi = self.STACK_DZ
        return bool(np.linalg.norm(a[:2] - b[:2]) < self.STACK_XY and lo < a[2] - b[2] < hi)

    def success(self, env: TwinEnv) -> bool:
        # on top and resting there: the robot no longer touches it
        return self._stacked(env) and not env.scene.held(env.data, "cube_a")

    def progress(self, env: TwinEnv) -> dict[str, float]:
        return {"lifted": float(self.lifted(env, "cube_a", self.LIFT) or self._stacked(env)),
                "stacked": float(self._stacked(env)), "released": float(self.success(env))}

    def device_check(self, env: TwinEnv) -> DeviceCheck:
        from .device_checks import DeviceCheck, stack_cube_check

        a, b = env.scene.objects["cube_a"], env.scene.objects["cube_b"]
        return DeviceCheck(stack_cube_check, (a.body, b.body), (),
                           (self.STACK_XY, *self.STACK_DZ, a.rest_z + self.LIFT), ("lifted", "stacked", "released"))

    def expert(self, env: TwinEnv) -> Expert:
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
    prompts = ("put the fruits in the basket", "arrange the fruits in the basket",
               "place all the fruit into the basket")
    FRUITS = ("apple", "lemon", "pear")
    INNER = 0.075  # half-size of the basket's inside
    RIM = 0.07  # a fruit inside is below this height above the basket's origin

    def _in_basket(self, env: TwinEnv, name: str) -> bool:
        b = env.data.xpos[env.scene.objects["basket"].body]
        p, _ = env.scene.object_pose(env.data, name)
        return bool(np.all(np.abs(p[:2] - b[:2]) < self.INNER) and p[2] < b[2] + self.RIM)

    def success(self, env: TwinEnv) -> bool:
        return all(self._in_basket(env, f) and not env.scene.held(env.data, f) for f in self.FRUITS)

    def progress(self, env: TwinEnv) -> dict[str, float]:
        inside = [self._in_basket(env, f) for f in self.FRUITS]
        return {"in_basket": float(np.mean(inside)), **{f"{f}_in": float(i) for f, i in zip(self.FRUITS, inside)}}

    def device_check(self, env: TwinEnv) -> DeviceCheck:
        from .device_checks import DeviceCheck, fruits_in_basket_check

        bodies = tuple(env.scene.objects[n].body for n in ("basket", *self.FRUITS))
        return DeviceCheck(fruits_in_basket_check, bodies, (), (self.INNER, self.RIM),
                           ("in_basket", *(f"{f}_in" for f in self.FRUITS)))

    def expert(self, env: TwinEnv) -> Expert:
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


# ---------------------------------------------------------------------------------------------- set_plates
@register_task
class SetPlates(Task):
    id = "set_plates"
    scene = "set_plates.toml"
    description = "put a plate on each of the two marks"
    horizon = 200
    prompts = ("set the plates on the marks", "put each plate on a blue mark",
               "place the two plates on the marked spots")
    PLATES = ("plate_a", "plate_b")
    MARKS = ("mark_a", "mark_b")
    TOL = 0.025  # m: a plate's centre within this of its mark
    SETTLED = 0.01  # m: and no higher than this above its rest height

    def _assignment(self, env: TwinEnv) -> list[tuple[str, str]]:
        """Plates to marks, nearest pairing first (any plate may go on any mark)."""
        pos = {n: env.data.xpos[env.scene.objects[n].body][:2] for n in (*self.PLATES, *self.MARKS)}
        a = float(np.linalg.norm(pos["plate_a"] - pos["mark_a"]) + np.linalg.norm(pos["plate_b"] - pos["mark_b"]))
        b = float(np.linalg.norm(pos["plate_a"] - pos["mark_b"]) + np.linalg.norm(pos["plate_b"] - pos["mark_a"]))
        return [("plate_a", "mark_a"), ("plate_b", "mark_b")] if a <= b else [("plate_a", "mark_b"),
                                                                              ("plate_b", "mark_a")]

    def _on_mark(self, env: TwinEnv, plate: str, mark: str) -> bool:
        p = env.scene.object_pose(env.data, plate)[0]
        m = env.data.xpos[env.scene.objects[mark].body]
        return bool(np.linalg.norm(p[:2] - m[:2]) < self.TOL and p[2] < env.scene.objects[plate].rest_z + self.SETTLED)

    def success(self, env: TwinEnv) -> bool:
        return all(self._on_mark(env, p, m) and not env.scene.held(env.data, p) for p, m in self._assignment(env))

    def progress(self, env: TwinEnv) -> dict[str, float]:
        return {"on_marks": float(np.mean([self._on_mark(env, p, m) for p, m in self._assignment(env)]))}

    def device_check(self, env: TwinEnv) -> DeviceCheck:
        from .device_checks import DeviceCheck, set_plates_check

        obs = env.scene.objects
        bodies = tuple(obs[n].body for n in (*self.PLATES, *self.MARKS))
        return DeviceCheck(set_plates_check, bodies, (),
                           (self.TOL, *(obs[p].rest_z + self.SETTLED for p in self.PLATES)), ("on_marks",))

    def expert(self, env: TwinEnv) -> Expert:
        ex = Expert(env)
        for plate, mark in self._assignment(env):
            _pick(ex, env, plate, symmetry=None, grasp_dz=0.0, lift=0.10)
            _place(ex, env, plate, lambda env, mark=mark, plate=plate: env.data.xpos[env.scene.objects[mark].body]
                   + [0, 0, env.scene.objects[plate].rest_z - env.scene.spec.table.height + 0.004], above=0.08)
        return ex


# ---------------------------------------------------------------------------------------------- push_buttons
@register_task
class PushButtons(Task):
    id = "push_buttons"
    scene = "push_buttons.toml"
    description = "press three buttons in a given order (they spring back: remember which are done)"
    horizon = 160
    needs_memory = True
    prompts = ("press the {first}, {second} and {third} buttons in that order",
               "push the {first} button, then the {second}, then the {third}",
               "press {first}, then {second}, then {third}")
    BUTTONS = ("button_0", "button_1", "button_2")
    COLORS = ("red", "green", "blue")
    DOWN, UP = -0.008, -0.004  # joint positions that count as pressed / released again

    def reset(self, env: TwinEnv, rng: np.random.Generator) -> None:
        super().reset(env, rng)
        colors = [str(c) for c in rng.permutation(self.COLORS)]  # which button wears which colour
        for b, c in zip(self.BUTTONS, colors, strict=True):
            _paint(env, b, COLORS[c])
        self.color_of = dict(zip(self.BUTTONS, colors, strict=True))
        self.order = [str(c) for c in rng.permutation(self.COLORS)]
        self.vars = {"first": self.order[0], "second": self.order[1], "third": self.order[2]}
        self.presses: list[str] = []
        self._down = {b: False for b in self.BUTTONS}

    def _depth(self, env: TwinEnv, b: str) -> float:
        return float(env.data.qpos[env.scene.objects[b].qpos])

    sample_hz = 200.0  # a tap shorter than a control period still counts

    def internal_state(self) -> dict:
        return {"presses": list(self.presses), "down": dict(self._down)}

    def set_internal_state(self, state: dict | None) -> None:
        if state:
            self.presses, self._down = list(state["presses"]), dict(state["down"])

    def on_sample(self, env: TwinEnv) -> None:
        for b in self.BUTTONS:
            d = self._depth(env, b)
            if not self._down[b] and d < self.DOWN:
                self._down[b] = True
                self.presses.append(self.color_of[b])
            elif self._down[b] and d > self.UP:
                self._down[b] = False

    def _correct(self) -> int:
        n = 0
        for got, want in zip(self.presses, self.order):
            if got != want:
                break
            n += 1
        return n

    def success(self, env: TwinEnv) -> bool:
        return self.presses == self.order

    def device_check(self, env: TwinEnv) -> DeviceCheck:
        from .device_checks import DeviceCheck, push_buttons_check, push_buttons_memory_size, push_buttons_sample

        qadr = tuple(int(env.scene.objects[b].qpos) for b in self.BUTTONS)
        return DeviceCheck(push_buttons_check, (), (), (self.DOWN, self.UP), ("correct_presses", "wrong_press"),
                           qadr=qadr, sample_kernel=push_buttons_sample, memory=self._memory,
                           memory_size=push_buttons_memory_size(len(self.BUTTONS)))

    @staticmethod
    def _memory(env: TwinEnv) -> list[int]:
        """``env``'s episode state as the device keeps it (dostwins.tasks.device_checks.push_buttons_sample): its
        own task's, as a batch's worlds each have their task."""
        from .device_checks import PRESS_SLOTS

        t = env.task
        c = t.COLORS.index
        presses = [c(p) for p in t.presses][:PRESS_SLOTS]
        return ([c(t.color_of[b]) for b in t.BUTTONS] + [c(o) for o in t.order]
                + [int(t._down[b]) for b in t.BUTTONS] + [len(t.presses)]
                + presses + [-1] * (PRESS_SLOTS - len(presses)))

    def progress(self, env: TwinEnv) -> dict[str, float]:
        wrong = len(self.presses) > self._correct()
        return {"correct_presses": self._correct() / 3.0, "wrong_press": float(wrong)}

    def expert(self, env: TwinEnv) -> Expert:
        ex = Expert(env)
        button_of = {c: b for b, c in self.color_of.items()}
        ex.grip([0.0], steps=3)  # fingers together: press with the fingertips

        def over(b: str, dz: float) -> Callable[[TwinEnv], list[Pose | None]]:
            def f(env: TwinEnv) -> list[Pose | None]:
                p = env.data.xpos[env.scene.objects[b].body] + [0, 0, 0.006 + dz]  # top of the button
                return [(world_to_base(env, p), top_down(env, 0, 0.0))]
            return f

        for color in self.order:
            b = button_of[color]
            ex.move(over(b, 0.05), grips=[0.0], speed=0.25)
            ex.move(over(b, -0.011), grips=[0.0], speed=0.08, hold=2)
            ex.move(over(b, 0.05), grips=[0.0], speed=0.15)
        return ex


# ---------------------------------------------------------------------------------------------- aloha_handover
@register_task
class AlohaHandover(Task):
    id = "aloha_handover"
    scene = "aloha_handover.toml"
    description = "ALOHA: pick the bar with the right arm and hand it over to the left arm"
    robots = ("aloha",)
    views = ("top", "left_wrist", "right_wrist")
    horizon = 150
    prompts = ("hand the bar over to the left arm", "pass the bar from the right gripper to the left gripper",
               "transfer the orange bar to the left hand")
    LEFT, RIGHT = 0, 1
    END = 0.048  # how far from the bar's centre each gripper holds it (the fingers must not meet)
    LIFT, RIGHT_LIFT = 0.08, 0.05  # m: the bar's lift for success, and for the right arm's progress
    LEFT_BODIES = "vx300s_left"  # in the names of the left arm's bodies (every other robot body is the right's)

    def _holders(self, env: TwinEnv) -> set[str]:
        return {("left" if self.LEFT_BODIES in n else "right") for n in env.scene.touching(env.data, "bar")
                if n.startswith(ROBOT_PREFIX)}

    def success(self, env: TwinEnv) -> bool:
        return self._holders(env) == {"left"} and self.lifted(env, "bar", self.LIFT)

    def progress(self, env: TwinEnv) -> dict[str, float]:
        h = self._holders(env)
        return {"right_lifted": float("right" in h and self.lifted(env, "bar", self.RIGHT_LIFT)),
                "both_hold": float(h == {"left", "right"}), "left_only": float(self.success(env))}

    def device_check(self, env: TwinEnv) -> DeviceCheck:
        from .device_checks import DeviceCheck, aloha_handover_check

        bar = env.scene.objects["bar"]
        left = self.LEFT_BODIES
        return DeviceCheck(aloha_handover_check, (bar.body,), (),
                           (bar.rest_z + self.LIFT, bar.rest_z + self.RIGHT_LIFT),
                           ("right_lifted", "both_hold", "left_only"),
                           groups=(lambda n: left in n, lambda n: left not in n))

    def _bar_end(self, env: TwinEnv, sign: float) -> tuple[np.ndarray, float]:
        """World position of a point END along the bar's axis (sign +1: the +x end), and the bar's yaw."""
        p, q = env.scene.object_pose(env.data, "bar")
        axis = quat_to_mat(q)[:, 0]
        return p + sign * self.END * axis, math.atan2(axis[1], axis[0])

    def expert(self, env: TwinEnv) -> Expert:
        ex = Expert(env)
        L, R = self.LEFT, self.RIGHT
        home_l, home_r = env.home_ee[L][1], env.home_ee[R][1]
        # the right gripper points down (its tool axis -z); the left one stays level, pointing at +x
        down_r = quat_mul(axis_angle_quat([0, 1, 0], -math.pi / 2), home_r)
        level_l = quat_mul(axis_angle_quat([0, 1, 0], -0.1), home_l)
        meet = np.array([0.0, 0.0, env.scene.spec.table.height + 0.22])

        def right_at(dz: float) -> Callable[[TwinEnv], list[Pose | None]]:
            def f(env: TwinEnv) -> list[Pose | None]:
                p, yaw = self._bar_end(env, +1.0)
                q = quat_mul(axis_angle_quat([0, 0, 1], yaw), down_r)
                return [None, (world_to_base(env, p + [0, 0, dz]), q)]
            return f

        ex.move(right_at(0.08), grips=[1.0, 1.0], speed=0.3)
        ex.move(right_at(0.004), grips=[1.0, 1.0], speed=0.12, hold=1)
        ex.grip([1.0, 0.0], steps=6)

        def carry(env: TwinEnv) -> list[Pose | None]:
            _, q = env.scene.binding.ee_pose(env.data, R)
            p_bar, _ = self._bar_end(env, +1.0)
            tcp = env.scene.binding.ee_pose(env.data, R)[0]
            offset = world_to_base(env, p_bar) - tcp
            # bring the bar's +x end to meet + (END, 0, 0): the bar's centre then sits at meet
            return [None, (world_to_base(env, meet + [self.END, 0, 0]) - offset, q)]

        ex.move(lambda env: [None, (env.scene.binding.ee_pose(env.data, R)[0] + [0, 0, 0.1],
                                    env.scene.binding.ee_pose(env.data, R)[1])], grips=[1.0, 0.0], speed=0.2)
        ex.move(carry, grips=[1.0, 0.0], speed=0.2, hold=2)

        def left_at(dx: float) -> Callable[[TwinEnv], list[Pose | None]]:
            def f(env: TwinEnv) -> list[Pose | None]:
                p, _ = self._bar_end(env, -1.0)
                return [(world_to_base(env, p + [dx, 0, 0]), level_l), None]
            return f

        ex.move(left_at(-0.08), grips=[1.0, 0.0], speed=0.3)
        ex.move(left_at(0.0), grips=[1.0, 0.0], speed=0.1, hold=1)
        ex.grip([0.0, 0.0], steps=6)
        ex.grip([0.0, 1.0], steps=5)
        ex.move(lambda env: [None, (env.scene.binding.ee_pose(env.data, R)[0] + [0, 0, 0.08],
                                    env.scene.binding.ee_pose(env.data, R)[1])], grips=[0.0, 1.0], speed=0.2)
        return ex
