"""System identification of the twin's drive from joint logs: bounded least squares on the replayed joints
(``mujoco.minimize.least_squares``, a Levenberg-Marquardt solver whose finite-difference Jacobian columns are
all replayed in one batch), parameters and confidence intervals from ``mujoco.sysid``.

The parameters (``drive_parameters``), per arm joint: ``kp`` and ``kv`` of its position actuator, its passive
``damping``, ``armature`` and ``frictionloss``; the gripper's ``kp`` and ``kv`` (every gripper of the robot,
as the calibration file's ``[gripper]`` table); one ``delay`` for all commands. Two are not separately
identifiable and are treated so:

- ``kv`` and ``damping`` both make a torque -c * qdot (unless the actuator saturates), so joint data determine
  only their sum. With both asked for, ``kv`` is fitted with ``damping`` held at its nominal value (the fitted kv
  carries the sum); asked for alone, ``damping`` is fitted with ``kv`` held. fit.json says so.
- ``delay``: the twin's drive delays commands by whole physics steps. The fit relaxes that to a continuous delay
  (targets blended between neighbouring steps, :mod:`dostwins.calib.rollouts`) so the solver has a gradient,
  starts from the best of a coarse scan, then rounds to the better neighbouring whole step and refits the rest
  with the delay held there: what is written is what the drive reproduces exactly.

The residual is (replayed - measured) joint positions at every log row of the training segments (rad; gripper
openings weighted by :data:`GRIPPER_WEIGHT`), divided by sqrt(rows). Parameters are scaled to O(1) for the
solver. After the fit the Jacobian gives 95% intervals (``mujoco.sysid.calculate_intervals``, the residual's
variance as the noise estimate): a parameter whose interval is infinite or wider than its value
(:data:`NOT_IDENTIFIED_REL`) was not excited by the data: it is put back to nominal, frozen, and the rest refit.
The intervals are linearized and assume independent residuals; errors that persist within a segment (a noisy
initial state, an unmodelled effect) make them optimistic, most for a joint with little link inertia of its own
(the Panda's joint 7: kp, kv, armature and friction loss nearly scale together).
"""

from __future__ import annotations

import copy
import math
import sys
import time
from dataclasses import dataclass, field
from typing import IO, Callable

import mujoco
import numpy as np
from mujoco import minimize as mj_minimize
from mujoco.sysid import Parameter, ParameterDict, calculate_intervals

from dexvla.progress import Progress

from ..robots.calibration import Calibration
from ..robots.spec import ROBOT_PREFIX
from .controller_options import FIT_FIELDS
from .rollouts import TwinReplay

GRIPPER_WEIGHT = 0.05  # residual weight of a gripper opening (0..1) against a joint's radians
IDENTIFIED_REL = 0.10  # 95% half-width at most this fraction of the value: identified
NOT_IDENTIFIED_REL = 1.0  # wider than the value itself (or infinite): the data did not excite it
EPS = 1e-5  # finite-difference step in scaled units
DELAY_SCAN_S = 0.01  # spacing of the delay scan that picks the starting delay
SCAN_SEGMENTS = 3  # training segments the delay scan replays
BLOCK_STALL_REL = 1e-2  # the block-Jacobian phase hands over to full steps at this (looser) stall
FULL_ITERS = 10  # iterations on the full Jacobian after the block phase
MU_FACTOR, MU_MAX = 10 ** 0.5, 1e4  # LM regularizer: a step that cannot cut the cost is given up in ~20 tries
RESTART_FACTOR = 3.0  # a joint fitting this many times worse than the median joint is restarted from nominal
ROUND_REFIT = 0.05  # a relaxed delay this close (steps) to its whole step needs no refit there


class _Stalled(Exception):
    def __init__(self, z: np.ndarray):
        self.z = z


@dataclass
class Spec:
    """One fitted quantity: where it goes and how it is scaled."""

    name: str  # "joint1.kp", "gripper.kv", "delay"
    joint: str | None  # arm joint, "gripper", or None (delay)
    field: str
    nominal: float
    lo: float
    hi: float
    scale: float


@dataclass
class FitOutcome:
    values: dict[str, float]  # name -> fitted value (delay in physics steps, whole)
    specs: list[Spec]
    half_widths: dict[str, float]  # name -> 95% half-width (delay: steps, from the relaxed fit)
    status: dict[str, str]  # name -> identified | weak | not identified
    notes: dict[str, str]
    held: dict[str, str]  # fields not fitted and why (kv/damping)
    iterations: int = 0
    cost: list[float] = field(default_factory=list)  # objective per iteration, all stages
    evaluations: int = 0


def _fmax(scene_model: mujoco.MjModel, aid: int, kp: float) -> float:
    if scene_model.actuator_forcelimited[aid]:
        return float(np.max(np.abs(scene_model.actuator_forcerange[aid])))
    return 0.05 * kp


def drive_parameters(replay: TwinReplay, nominal: Calibration, fit: tuple[str, ...], joints: list[str],
                     max_delay_s: float, gripper: bool = True) -> tuple[list[Spec], dict[str, str]]:
    """The quantities to fit (and the fields held, with why), from the nominal calibration: ``fit``'s fields of
    ``joints``, of the gripper (``gripper`` and the logs have it), and the delay."""
    m, robot = replay.scene.model, replay.scene.robot
    unknown = [f for f in fit if f not in FIT_FIELDS]
    if unknown:
        raise ValueError(f"--fit: unknown {', '.join(unknown)} (fields: {', '.join(FIT_FIELDS)})")
    held: dict[str, str] = {}
    fields = [f for f in ("kp", "kv", "damping", "armature", "frictionloss") if f in fit]
    if "kv" in fields and "damping" in fields:
        fields.remove("damping")
        held["damping"] = ("not identifiable apart from kv: MuJoCo applies both as a torque -c*qdot, so joint data "
                           "fix only kv + damping; damping is kept at nominal and the fitted kv carries the sum")
    act_of = {j: a for arm in robot.arms for j, a in zip(arm.joints, arm.actuators, strict=True)}
    specs: list[Spec] = []
    for j in joints:
        v = nominal.joints[j]
        aid = m.actuator(ROBOT_PREFIX + act_of[j]).id
        fmax = _fmax(m, aid, v["kp"])
        for f in fields:
            x = float(v[f])
            if f == "kp":
                specs.append(Spec(f"{j}.kp", j, f, x, 0.2 * x, 5.0 * x, x))
            elif f == "kv":
                s = x if x > 0 else 0.1 * v["kp"]
                specs.append(Spec(f"{j}.kv", j, f, x, 0.0, max(10 * x, s * 10), s))
            elif f == "damping":
                s = x if x > 0 else max(0.05 * v["kv"], 0.1)
                specs.append(Spec(f"{j}.damping", j, f, x, 0.0, max(10 * x, 10 * s), s))
            elif f == "armature":
                s = x if x > 0 else 0.01
                specs.append(Spec(f"{j}.armature", j, f, x, 0.0, max(10 * x, 1.0), s))
            else:
                s = 0.01 * fmax
                specs.append(Spec(f"{j}.frictionloss", j, f, x, 0.0, max(0.2 * fmax, 2 * x), s))
    if replay.n_grip and gripper:
        g = nominal.gripper
        if "kp" in fit:
            specs.append(Spec("gripper.kp", "gripper", "kp", g["kp"], 0.2 * g["kp"], 5 * g["kp"], g["kp"]))
        if "kv" in fit:
            s = g["kv"] if g["kv"] > 0 else 0.1 * math.sqrt(g["kp"])
            specs.append(Spec("gripper.kv", "gripper", "kv", g["kv"], 0.0, 10 * s, s))
    if "delay" in fit:
        h = replay.h
        nom = nominal.delay_s / h
        hi = min(max_delay_s / h, replay.max_delay - 1.001)
        specs.append(Spec("delay", None, "delay", round(nom), 0.0, hi, 10.0))
    return specs, held


def calibration_of(nominal: Calibration, specs: list[Spec], values: dict[str, float], h: float) -> Calibration:
    """``nominal`` with the fitted values in it (delay: steps -> seconds)."""
    joints = {j: dict(v) for j, v in nominal.joints.items()}
    gripper = dict(nominal.gripper)
    delay = nominal.delay_s
    for s in specs:
        v = float(values[s.name])
        if s.joint is None:
            delay = round(v) * h
        elif s.joint == "gripper":
            gripper[s.field] = v
        else:
            joints[s.joint][s.field] = v
    return Calibration(robot=nominal.robot, delay_s=round(delay, 9), joints=joints, gripper=gripper,
                       source="fitted")


class DriveFit:
    """The least-squares problem over the training segments of ``replay``."""

    def __init__(self, replay: TwinReplay, nominal: Calibration, specs: list[Spec], train: list[int],
                 stream: IO[str] | None = None, progress: bool = True):
        self.replay, self.nominal, self.train = replay, nominal, train
        self.specs = specs
        self.scene = replay.scene
        self.stream = stream if stream is not None else sys.stderr
        self.progress = progress
        self._base = self.scene.model
        self._grip_base = (self._base.actuator_gainprm.copy(), self._base.actuator_biasprm.copy())
        self._pool: list[mujoco.MjModel] = []
        self.weights = np.r_[np.ones(replay.n_arm), np.full(replay.n_grip, GRIPPER_WEIGHT)]
        self.rows = sum(len(replay.segments[s].steps) for s in train)
        self.evaluations = 0
        self.cost_trace: list[float] = []
        self.iterations = 0
        # the sysid parameter set: bounds, nominal values, frozen flags
        self.params = ParameterDict()
        for s in specs:
            self.params.add(Parameter(s.name, s.nominal, s.lo, s.hi))
        self.frozen: dict[str, float] = {}

    # ------------------------------------------------------------------------------------------ models
    def _model(self, i: int) -> mujoco.MjModel:
        while len(self._pool) <= i:
            self._pool.append(copy.copy(self._base))
        return self._pool[i]

    def values_of(self, z: np.ndarray) -> dict[str, float]:
        """Scaled free variables -> every parameter's value (frozen ones at theirs)."""
        out = dict(self.frozen)
        for s, zi in zip(self.free, z, strict=True):
            out[s.name] = float(zi) * s.scale
        return out

    @property
    def free(self) -> list[Spec]:
        return [s for s in self.specs if s.name not in self.frozen]

    def configure(self, model: mujoco.MjModel, values: dict[str, float]) -> float:
        """Write the values into ``model`` (through :meth:`Calibration.apply`, as a scene applies a file);
        returns the delay in (fractional) physics steps."""
        model.actuator_gainprm[:] = self._grip_base[0]
        model.actuator_biasprm[:] = self._grip_base[1]
        cal = calibration_of(self.nominal, self.specs, {**{s.name: s.nominal for s in self.specs}, **values},
                             self.replay.h)
        cal.apply(model, self.scene.robot)
        delay = values.get("delay")
        return float(delay) if delay is not None else self.nominal.delay_s / self.replay.h

    # ------------------------------------------------------------------------------------------ residual
    def predict(self, value_sets: list[dict[str, float]], segs: list[int]) -> list[list[np.ndarray]]:
        models, delays = [], []
        for i, vals in enumerate(value_sets):
            mdl = self._model(i)
            delays.append(self.configure(mdl, vals))
            models.append(mdl)
        self.evaluations += len(value_sets)
        return self.replay.simulate(models, delays, segs)

    def residual_of(self, preds: list[np.ndarray], segs: list[int]) -> np.ndarray:
        parts = [((p - self.replay.measured(s)) * self.weights).ravel() for p, s in zip(preds, segs, strict=True)]
        n = sum(len(self.replay.segments[s].steps) for s in segs)
        return np.concatenate(parts) / math.sqrt(n)

    def residual(self, z: np.ndarray) -> np.ndarray:
        """mujoco.minimize's residual: z is (n,) or (n, k) for k points at once (finite differences)."""
        Z = z.reshape(len(self.free), -1)
        sets = [self.values_of(Z[:, i]) for i in range(Z.shape[1])]
        preds = self.predict(sets, self.train)
        r = np.stack([self.residual_of(p, self.train) for p in preds], axis=1)
        return r if z.ndim == 2 else r[:, 0]

    def cost(self, values: dict[str, float], segs: list[int] | None = None) -> float:
        segs = self.train if segs is None else segs
        return float(0.5 * np.sum(self.residual_of(self.predict([values], segs)[0], segs) ** 2))

    # ------------------------------------------------------------------------------------------ solve
    def solve(self, z0: np.ndarray, max_iters: int, label: str, full_iters: int = FULL_ITERS) -> np.ndarray:
        """Levenberg-Marquardt from ``z0``: up to ``max_iters`` iterations on the block Jacobian (cheap: one
        replay per field) until they stall, then up to ``full_iters`` on the full finite-difference Jacobian
        (one replay per parameter), which finishes what the block steps leave in coupled directions."""
        lo = np.array([s.lo / s.scale for s in self.free])
        hi = np.array([s.hi / s.scale for s in self.free])
        z = np.clip(z0, lo, hi)
        z = np.where(z <= lo, lo + 0.005 * (hi - lo), z)  # just off a lower bound (friction loss, nominally 0)
        z = self._lm(z, lo, hi, max_iters, f"{label} (block steps)", self.block_jacobian, BLOCK_STALL_REL)
        if full_iters:
            z = self._lm(z, lo, hi, full_iters, f"{label} (full steps)", None, 0.0)
        return z

    def _lm(self, z0: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_iters: int, label: str,
            jacobian: Callable | None, stall: float) -> np.ndarray:
        bar = Progress(f"calibrate controller: {label}", max_iters, unit="iterations", enabled=self.progress,
                       stream=self.stream)

        def on_iter(trace: list) -> None:
            obj = float(trace[-1].objective)
            self.cost_trace.append(obj)
            self.iterations += 1
            if bar.done < bar.total:
                bar.update(1, f"cost {obj:.4g}, {self.evaluations} replays")
            objs = [float(t.objective) for t in trace]
            # stalled: two iterations cut the cost by less than ``stall`` of it, or (full steps) by less than a
            # tenth of what moving one parameter by one standard error would (the noise: cost / residuals)
            floor = 0.1 * objs[-1] / max(1, self.rows * len(self.replay.columns)) if jacobian is None else 0.0
            if len(objs) >= 3 and objs[-3] - objs[-1] <= (stall * objs[-3] if jacobian is not None else floor):
                raise _Stalled(np.asarray(trace[-1].candidate, dtype=np.float64).reshape(-1))

        try:
            z, _trace = mj_minimize.least_squares(z0, self.residual, bounds=[lo, hi], eps=EPS, max_iter=max_iters,
                                                  jacobian=jacobian, x_scale="jac", mu_factor=MU_FACTOR,
                                                  mu_max=MU_MAX,
                                                  verbose=mj_minimize.Verbosity.SILENT, iter_callback=on_iter,
                                                  xtol=1e-8, gtol=1e-12)
        except _Stalled as s:  # two iterations gained (relatively) little: the best point so far
            z = s.z
        finally:
            bar.close()
        return np.asarray(z, dtype=np.float64).reshape(-1)

    def jacobian(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(residual, Jacobian in scaled units) at ``z``."""
        lo = np.array([s.lo / s.scale for s in self.free])
        hi = np.array([s.hi / s.scale for s in self.free])
        r = self.residual(z)
        J, _ = mj_minimize.jacobian_fd(self.residual, z.reshape(-1, 1), r.reshape(-1, 1), EPS, 0,
                                       bounds=[lo.reshape(-1, 1), hi.reshape(-1, 1)])
        return r, np.asarray(J)

    def block_jacobian(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """A Jacobian from one replay per field (kp of every joint perturbed together, then kv, ...) and one
        for the delay: a joint's parameters move mostly that joint's residuals, so each perturbed replay's
        change in joint j's columns is credited to joint j's parameter (the cross-coupling through the arm's
        dynamics is left out). The solver's steps still follow the true residual; the intervals use the full
        finite-difference Jacobian (:meth:`jacobian`)."""
        free = self.free
        lo = np.array([s.lo / s.scale for s in free])
        hi = np.array([s.hi / s.scale for s in free])
        x = x.reshape(-1)
        r = r.reshape(-1)
        step = np.where(x > 0.5 * (lo + hi), -EPS, EPS) * np.maximum(1.0, np.abs(x))
        groups: dict[str, list[int]] = {}
        for i, s in enumerate(free):
            groups.setdefault("delay" if s.joint is None else s.field, []).append(i)
        Z = np.repeat(x[:, None], len(groups), axis=1)
        for g, idx in enumerate(groups.values()):
            Z[idx, g] = np.clip(x[idx] + step[idx], lo[idx], hi[idx])
        R = self.residual(Z)
        col = np.arange(len(r)) % len(self.replay.columns)
        n_arm = self.replay.n_arm
        joints = self.replay.scene.binding.robot.arms
        names = [j for a in joints for j in a.joints]
        J = np.zeros((len(r), len(free)))
        for g, idx in enumerate(groups.values()):
            dr = R[:, g] - r
            for i in idx:
                s = free[i]
                h = Z[i, g] - x[i]
                if s.joint is None:
                    J[:, i] = dr / h
                    continue
                mask = col >= n_arm if s.joint == "gripper" else col == names.index(s.joint)
                J[mask, i] = dr[mask] / h
        return J

    def z_of(self, values: dict[str, float]) -> np.ndarray:
        return np.array([values[s.name] / s.scale for s in self.free])


def scan_delay(fit: DriveFit, values: dict[str, float], log: Callable[[str], None]) -> float:
    """The best whole-step delay on a coarse grid, the other parameters at ``values``."""
    spec = next(s for s in fit.specs if s.name == "delay")
    step = max(1, int(round(DELAY_SCAN_S / fit.replay.h)))
    grid = np.arange(0, int(spec.hi) + 1, step, dtype=np.float64)
    sets = [{**values, "delay": float(d)} for d in grid]
    segs = fit.train[:SCAN_SEGMENTS]
    preds = fit.predict(sets, segs)
    costs = [0.5 * float(np.sum(fit.residual_of(p, segs) ** 2)) for p in preds]
    best = float(grid[int(np.argmin(costs))])
    ms = 1000 * fit.replay.h
    log(f"delay scan: {len(grid)} delays 0..{grid[-1] * ms:.0f} ms, best {best * ms:.0f} ms (cost {min(costs):.4g})")
    return best


def restart_outliers(fit: DriveFit, values: dict[str, float], say: Callable[[str], None]) -> dict[str, float]:
    """The parameters of joints whose training RMSE is over :data:`RESTART_FACTOR` times the median joint's
    (a local minimum: the solver settled one joint in a basin an early wrong delay led it to), put back to
    nominal for a second fit; empty when every joint fits alike."""
    preds = fit.predict([values], fit.train)[0]
    err = np.concatenate([p - fit.replay.measured(s) for p, s in zip(preds, fit.train, strict=True)])
    rmse = np.sqrt((err[:, :fit.replay.n_arm] ** 2).mean(axis=0))
    names = [j for a in fit.scene.robot.arms for j in a.joints]
    med = float(np.median(rmse))
    bad = [names[i] for i in np.flatnonzero(rmse > RESTART_FACTOR * med)]
    out = {s.name: s.nominal for s in fit.free if s.joint in bad}
    if out:
        say(f"{', '.join(bad)}: training RMSE {', '.join(f'{rmse[names.index(b)]:.3g}' for b in bad)} rad vs the "
            f"median joint's {med:.3g}: restarting their parameters from nominal")
    return out


def identify(replay: TwinReplay, nominal: Calibration, specs: list[Spec], held: dict[str, str], train: list[int],
             max_iters: int = 40, stream: IO[str] | None = None, progress: bool = True) -> FitOutcome:
    """Fit ``specs`` on the ``train`` segments; see the module docstring for the stages."""
    stream = stream if stream is not None else sys.stderr
    say = (lambda msg: print(f"calibrate controller: {msg}", file=stream, flush=True)) if progress else \
        (lambda msg: None)
    fit = DriveFit(replay, nominal, specs, train, stream, progress)
    values = {s.name: s.nominal for s in specs}
    has_delay = any(s.name == "delay" for s in specs)
    t0 = time.perf_counter()
    say(f"{len(specs)} parameters, {len(train)} training segments ({fit.rows} rows), nominal cost "
        f"{fit.cost(values):.4g}")
    if has_delay:
        values["delay"] = scan_delay(fit, values, say)
    # stage 1: everything, the delay relaxed to a continuous one
    values = fit.values_of(fit.solve(fit.z_of(values), max_iters, "fit"))
    if has_delay:  # stage 2: the delay on the drive's grid of whole physics steps, the rest refit there
        d = values["delay"]
        cands = sorted({math.floor(d), math.ceil(d)})
        costs = [fit.cost({**values, "delay": float(c)}) for c in cands] if len(cands) > 1 else [0.0]
        values["delay"] = float(cands[int(np.argmin(costs))])
        say(f"delay {d:.2f} steps relaxed -> {values['delay']:.0f} steps "
            f"({values['delay'] * replay.h * 1000:.0f} ms) on the drive's grid")
        fit.frozen["delay"] = values["delay"]
        if abs(d - values["delay"]) > ROUND_REFIT:
            values = fit.values_of(fit.solve(fit.z_of(values), max(5, max_iters // 3), "refit at the whole-step delay",
                                             full_iters=3))
    status: dict[str, str] = {}
    notes: dict[str, str] = {}
    restarted = restart_outliers(fit, values, say)
    if restarted:
        values = fit.values_of(fit.solve(fit.z_of({**values, **restarted}), max(5, max_iters // 2),
                                         "refit after the restart", full_iters=3))
        for name in restarted:
            notes[name] = "restarted from nominal: its joint tracked far worse than the others after the first fit"
    half: dict[str, float] = {}
    while True:  # intervals from the full Jacobian (the delay's too, at its whole step); unexcited ones out
        delay_frozen = fit.frozen.pop("delay", None) if "delay" not in status else None
        r, J = fit.jacobian(fit.z_of(values))
        _, hw = calculate_intervals([r], J)
        for sp, w in zip(fit.free, hw, strict=True):
            half[sp.name] = float(w * sp.scale)
        if delay_frozen is not None:
            fit.frozen["delay"] = delay_frozen
        dropped = []
        for sp in specs:
            if status.get(sp.name) == "not identified":
                continue
            w, v = half[sp.name], values[sp.name]
            rel = w / max(abs(v), 1e-3 * sp.scale)
            if not math.isfinite(rel) or rel > NOT_IDENTIFIED_REL:
                status[sp.name] = "not identified"
                ci = "infinite" if not math.isfinite(w) else f"+-{w:.3g}"
                notes[sp.name] = f"the data did not excite it (95% interval {ci}); left at nominal {sp.nominal:g}"
                dropped.append(sp)
            else:
                status[sp.name] = "identified" if rel <= IDENTIFIED_REL else "weak"
        if not dropped:
            break
        for sp in dropped:
            values[sp.name] = sp.nominal if sp.name != "delay" else float(round(sp.nominal))
            fit.frozen[sp.name] = values[sp.name]
        say(f"not excited: {', '.join(sp.name for sp in dropped)} (back to nominal); refitting the rest")
        if not fit.free:
            break
        values = fit.values_of(fit.solve(fit.z_of(values), max(5, max_iters // 3), "refit without them",
                                         full_iters=3))
    say(f"done in {time.perf_counter() - t0:.1f} s: cost {fit.cost(values):.4g}, {fit.iterations} iterations, "
        f"{fit.evaluations} replays")
    return FitOutcome(values, specs, half, status, notes, held, fit.iterations, fit.cost_trace, fit.evaluations)
