"""Controllers: an action per control step -> position targets for the arm joints and the grippers.

Every controller has the same interface. The action holds, per arm in the robot's order, the arm part
then one gripper value in [0 (closed), 1 (open)]:

- ``joint``: absolute joint position targets (rad), tracked by the joints' position actuators (PD);
- ``ee_delta``: a change of the commanded tool pose: dx, dy, dz (m, robot base frame) and a rotation
  vector (rad) about axes of the arm's home tool frame, so that for small turns drx, dry, drz move the
  state's roll, pitch, yaw the same way; solved to joint targets with differential IK (mink);
- ``ee_abs``: the tool centre point's pose in the base frame: x, y, z (m), roll, pitch, yaw (rad).

Orientations as Euler angles (states, ``ee_abs`` actions) are relative to the arm's home tool
orientation, so a tool pointing down at the table reads (0, 0, 0), far from the +-pi wrap.

:data:`DEFAULT_CONTROLLER` (``ee_abs``) is the default of the env, collection and evaluation: absolute
targets, which the training side (``dexvla data stats``, an Exp's ``action.mode=delta``) differences itself.
A controller's ``absolute_form`` is the controller that runs its actions once a client has integrated them
into absolute targets (``ee_delta`` -> ``ee_abs``; the others are their own).

Each also says what state it records (joint positions + gripper for ``joint``; tool pose as xyz + rpy
+ gripper for the end-effector controllers), what its actions mean for Dexdata, and how to turn an
end-effector target into its own action (``action_for``), which the scripted experts use so that
demonstrations come out in any controller's action space.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Callable, ClassVar

import mujoco
import numpy as np

from ..geometry import euler_to_quat, quat_conj, quat_mul, quat_to_euler, quat_to_rotvec, rotvec_to_quat
from .binding import RobotBinding

if TYPE_CHECKING:  # the IK solver (mink, qpsolvers) loads with the env, not with the registry the CLI reads
    from .ik import RobotIK

EE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")
DEFAULT_CONTROLLER = "ee_abs"


class Controller(ABC):
    name: ClassVar[str]
    meaning: ClassVar[str]  # how a chunk of these actions reads in Dexdata: "absolute" or "delta"
    absolute_form: ClassVar[str]  # the controller taking these actions integrated into absolute targets

    def __init__(self, binding: RobotBinding, ik: RobotIK):
        self.binding = binding
        self.ik = ik
        self.model = binding.model
        self.ref_quats = [q for _p, q in ik.forward(binding.home)]  # home tool orientations (base frame)

    # ---- layout
    @abstractmethod
    def arm_action_names(self, arm: int) -> list[str]: ...

    def arm_state_names(self, arm: int) -> list[str]:
        return list(EE_NAMES)

    def _names(self, per_arm: Callable[[int], list[str]]) -> list[str]:
        out = []
        for i, a in enumerate(self.binding.arms):
            p = "" if a.spec.name == "arm" else f"{a.spec.name}/"
            out += [p + n for n in per_arm(i)] + [p + "gripper"]
        return out

    def action_names(self) -> list[str]:
        return self._names(self.arm_action_names)

    def state_names(self) -> list[str]:
        return self._names(self.arm_state_names)

    @property
    def action_dim(self) -> int:
        return len(self.action_names())

    def gripper_dims(self) -> list[int]:
        return [i for i, n in enumerate(self.action_names()) if n.endswith("gripper")]

    def state(self, data: mujoco.MjData) -> np.ndarray:
        return np.concatenate([np.r_[self.arm_state(data, i), self.binding.gripper_opening(data, i)]
                               for i in range(len(self.binding.arms))]).astype(np.float32)

    @abstractmethod
    def arm_state(self, data: mujoco.MjData, arm: int) -> np.ndarray: ...

    def periodic_dims(self) -> list[int]:
        return []

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if getattr(self, "_bounds", None) is None:  # fixed per controller: computed once
            lo, hi = [], []
            for i in range(len(self.binding.arms)):
                a_lo, a_hi = self.arm_bounds(i)
                lo += [*a_lo, 0.0]
                hi += [*a_hi, 1.0]
            self._bounds = np.asarray(lo, dtype=np.float32), np.asarray(hi, dtype=np.float32)
            self._sizes = [len(self.arm_action_names(i)) for i in range(len(self.binding.arms))]
        return self._bounds

    @abstractmethod
    def arm_bounds(self, arm: int) -> tuple[np.ndarray, np.ndarray]: ...

    # ---- control
    def reset(self, data: mujoco.MjData) -> None:
        pass

    def internal_state(self) -> list | None:
        """What the controller carries between steps (for exact replay); None if nothing."""
        return None

    def set_internal_state(self, state: list | None) -> None:
        pass

    def split(self, action: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """The action as (arm parts, gripper commands); raises ValueError on a bad shape or non-finite values."""
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (self.action_dim,):
            raise ValueError(f"{self.name} action has {action.size} values, expected {self.action_dim} "
                             f"({', '.join(self.action_names())})")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"{self.name} action holds NaN or inf")
        lo, hi = self.action_bounds()
        action = np.clip(action, lo, hi)
        parts, grips, i = [], [], 0
        for k in self._sizes:
            parts.append(action[i: i + k])
            grips.append(action[i + k])
            i += k + 1
        return parts, np.asarray(grips)

    @abstractmethod
    def arm_targets(self, data: mujoco.MjData, parts: list[np.ndarray]) -> np.ndarray:
        """Joint position targets of all arms for the arm parts of an action."""

    def targets(self, data: mujoco.MjData, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(arm joint targets, gripper actuator controls) for one control step."""
        parts, grips = self.split(action)
        return self.arm_targets(data, parts), self.binding.gripper_ctrl(grips)

    @abstractmethod
    def action_for(self, data: mujoco.MjData, ee_targets: list[tuple[np.ndarray, np.ndarray]],
                   grips: list[float]) -> np.ndarray:
        """The action that drives each arm's tool to ``ee_targets`` [(xyz, wxyz), base frame]."""

    def _ik_targets(self, data: mujoco.MjData, ee_targets: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        return self.ik.solve(self.binding.joint_positions(data), ee_targets)

    @staticmethod
    def _pack(parts: list[np.ndarray], grips: list[float]) -> np.ndarray:
        return np.concatenate([np.r_[p, g] for p, g in zip(parts, grips, strict=True)]).astype(np.float32)


class JointPositionController(Controller):
    name = "joint"
    meaning = "absolute"
    absolute_form = "joint"

    def arm_action_names(self, arm: int) -> list[str]:
        return [j.split("/")[-1] for j in self.binding.arms[arm].spec.joints]

    def arm_state_names(self, arm: int) -> list[str]:
        return self.arm_action_names(arm)

    def arm_state(self, data: mujoco.MjData, arm: int) -> np.ndarray:
        return data.qpos[self.binding.arms[arm].qpos]

    def arm_bounds(self, arm: int) -> tuple[np.ndarray, np.ndarray]:
        a = self.binding.arms[arm]
        r = self.model.actuator_ctrlrange[a.actuators]
        limited = self.model.actuator_ctrllimited[a.actuators].astype(bool)
        lo = np.where(limited, r[:, 0], -math.pi)
        hi = np.where(limited, r[:, 1], math.pi)
        return lo, hi

    def arm_targets(self, data: mujoco.MjData, parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts)

    def action_for(self, data: mujoco.MjData, ee_targets: list[tuple[np.ndarray, np.ndarray]],
                   grips: list[float]) -> np.ndarray:
        q = self._ik_targets(data, ee_targets)
        parts, i = [], 0
        for a in self.binding.arms:
            parts.append(q[i: i + a.n])
            i += a.n
        return self._pack(parts, grips)


class EEDeltaController(Controller):
    """Deltas move a commanded tool pose (not the measured one), so a zero action holds the arm where it
    was told to be: position actuators sag under gravity, and re-anchoring on the measured pose every
    step would let that sag accumulate. The commanded pose is pulled back to within ``max_lag`` of the
    measured one (contact, an unreachable target), so it never winds up far from the arm."""

    name = "ee_delta"
    meaning = "delta"
    absolute_form = "ee_abs"

    def __init__(self, binding: RobotBinding, ik: RobotIK, max_step: float = 0.05, max_turn: float = 0.3,
                 max_lag: float = 0.03, max_lag_turn: float = 0.3):
        super().__init__(binding, ik)
        self.max_step, self.max_turn, self.max_lag, self.max_lag_turn = max_step, max_turn, max_lag, max_lag_turn
        self._targets: list[tuple[np.ndarray, np.ndarray]] = []

    def reset(self, data: mujoco.MjData) -> None:
        self._targets = [self.binding.ee_pose(data, i) for i in range(len(self.binding.arms))]

    def internal_state(self) -> list | None:
        return [np.r_[p, q].tolist() for p, q in self._targets]

    def set_internal_state(self, state: list | None) -> None:
        self._targets = [(np.asarray(t[:3], dtype=np.float64), np.asarray(t[3:], dtype=np.float64))
                         for t in (state or [])]

    def commanded(self, data: mujoco.MjData, arm: int) -> tuple[np.ndarray, np.ndarray]:
        """The commanded tool pose of ``arm``, no further than ``max_lag`` (m) and ``max_lag_turn`` (rad)
        from the measured pose."""
        if not self._targets:
            self.reset(data)
        pos, quat = self._targets[arm]
        mpos, mquat = self.binding.ee_pose(data, arm)
        lag = pos - mpos
        n = np.linalg.norm(lag)
        if n > self.max_lag:
            pos = mpos + lag * (self.max_lag / n)
        turn = quat_to_rotvec(quat_mul(quat, quat_conj(mquat)))
        a = np.linalg.norm(turn)
        if a > self.max_lag_turn:
            quat = quat_mul(rotvec_to_quat(turn * (self.max_lag_turn / a)), mquat)
        return pos, quat

    def _to_base(self, arm: int, r: np.ndarray) -> np.ndarray:
        """A rotation as a unit quaternion in the base frame, from a rotation vector in the home tool frame."""
        ref = self.ref_quats[arm]
        return quat_mul(quat_mul(ref, rotvec_to_quat(r)), quat_conj(ref))

    def arm_action_names(self, arm: int) -> list[str]:
        return ["dx", "dy", "dz", "drx", "dry", "drz"]

    def arm_state(self, data: mujoco.MjData, arm: int) -> np.ndarray:
        return _ee_state(self, data, arm)

    def periodic_dims(self) -> list[int]:
        return _ee_periodic(self)

    def arm_bounds(self, arm: int) -> tuple[np.ndarray, np.ndarray]:
        b = np.r_[[self.max_step] * 3, [self.max_turn] * 3]
        return -b, b

    def ee_targets(self, data: mujoco.MjData, parts: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        """The tool poses the arm parts of an action command [(xyz, wxyz), base frame], kept as the commanded
        poses."""
        targets = []
        for i, p in enumerate(parts):
            pos, quat = self.commanded(data, i)
            targets.append((pos + p[:3], quat_mul(self._to_base(i, p[3:6]), quat)))
        self._targets = targets
        return targets

    def arm_targets(self, data: mujoco.MjData, parts: list[np.ndarray]) -> np.ndarray:
        return self._ik_targets(data, self.ee_targets(data, parts))

    def action_for(self, data: mujoco.MjData, ee_targets: list[tuple[np.ndarray, np.ndarray]],
                   grips: list[float]) -> np.ndarray:
        parts = []
        for i, (tpos, tquat) in enumerate(ee_targets):
            pos, quat = self.commanded(data, i)
            d = np.asarray(tpos) - pos
            n = np.linalg.norm(d)
            if n > self.max_step:
                d *= self.max_step / n
            ref = self.ref_quats[i]  # the turn, expressed about the home tool frame's axes
            r = quat_to_rotvec(quat_mul(quat_mul(quat_conj(ref), quat_mul(tquat, quat_conj(quat))), ref))
            a = np.linalg.norm(r)
            if a > self.max_turn:
                r *= self.max_turn / a
            parts.append(np.r_[d, r])
        return self._pack(parts, grips)


class EEAbsoluteController(Controller):
    name = "ee_abs"
    meaning = "absolute"
    absolute_form = "ee_abs"

    def arm_action_names(self, arm: int) -> list[str]:
        return list(EE_NAMES)

    def arm_state(self, data: mujoco.MjData, arm: int) -> np.ndarray:
        return _ee_state(self, data, arm)

    def periodic_dims(self) -> list[int]:
        return _ee_periodic(self)

    def arm_bounds(self, arm: int) -> tuple[np.ndarray, np.ndarray]:
        return (np.r_[[-2.0] * 3, [-math.pi] * 3], np.r_[[2.0] * 3, [math.pi] * 3])

    def ee_targets(self, data: mujoco.MjData, parts: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        """The tool poses the arm parts of an action command [(xyz, wxyz), base frame]."""
        return [(p[:3], quat_mul(self.ref_quats[i], euler_to_quat(p[3:6]))) for i, p in enumerate(parts)]

    def arm_targets(self, data: mujoco.MjData, parts: list[np.ndarray]) -> np.ndarray:
        return self._ik_targets(data, self.ee_targets(data, parts))

    def action_for(self, data: mujoco.MjData, ee_targets: list[tuple[np.ndarray, np.ndarray]],
                   grips: list[float]) -> np.ndarray:
        return self._pack([np.r_[np.asarray(p), _rel_euler(self, i, q)] for i, (p, q) in enumerate(ee_targets)],
                          grips)


def _rel_euler(ctrl: Controller, arm: int, quat: np.ndarray) -> np.ndarray:
    return quat_to_euler(quat_mul(quat_conj(ctrl.ref_quats[arm]), quat))


def _ee_state(ctrl: Controller, data: mujoco.MjData, arm: int) -> np.ndarray:
    pos, quat = ctrl.binding.ee_pose(data, arm)
    return np.r_[pos, _rel_euler(ctrl, arm, quat)]


def _ee_periodic(ctrl: Controller) -> list[int]:
    names = ctrl.state_names()
    return [i for i, n in enumerate(names) if n.split("/")[-1] in ("roll", "pitch", "yaw")]


CONTROLLERS = {c.name: c for c in (JointPositionController, EEDeltaController, EEAbsoluteController)}


def controller_class(name: str) -> type[Controller]:
    """The controller class registered as ``name`` (a KeyError naming the controllers if none)."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise KeyError(f"no controller {name!r}; controllers are {', '.join(CONTROLLERS)}") from None


def make_controller(name: str, binding: RobotBinding, ik: RobotIK) -> Controller:
    return controller_class(name)(binding, ik)
