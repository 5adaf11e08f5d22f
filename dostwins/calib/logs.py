"""Joint logs: the recordings controller calibration reads, in every accepted format, as one :class:`JointLog`.

A log is what a robot's controller did at its own rate: per row the time, the commanded joint targets and the
measured joint positions (and, where the recording has them, measured velocities and other signals). Formats:

- **CSV** (``.csv``): a header line, then one row per controller tick. Columns, in any order::

      t,q_cmd.joint1,...,q_cmd.joint7,q_cmd.gripper,q_meas.joint1,...,q_meas.gripper[,qd_meas.joint1,...][,...]

  ``t`` in seconds, strictly increasing; ``q_cmd.<joint>`` the commanded target and ``q_meas.<joint>`` the
  measured position (rad, or m for a slide joint) of **every** arm joint of the robot; ``<joint>`` is the joint's
  name in the robot model (``joint1``, ``vx300s_left/waist``) or as the ``joint`` controller names it in datasets
  (``left/waist``). The gripper is optional (both ``q_cmd.gripper`` and ``q_meas.gripper``, per arm
  ``left/gripper``...): command and opening in [0 closed, 1 open]. ``qd_meas.<joint>`` (rad/s), optional, gives
  the measured velocities (the replay's initial states use them; else they are differenced from ``q_meas``).
  Any other column is kept as an extra signal, grouped by the part before its first dot (``tau.joint1`` ->
  ``extras["tau"]``).
- **NPZ** (``.npz``): the same columns, each a 1-D array of one length stored under its column name
  (``np.savez(path, **{"t": t, "q_cmd.joint1": ...})``); read with ``allow_pickle=False``.
- **Dexdata**: a dataset folder (every episode in ``jsonl/``) or one episode's ``jsonl/<episode>.jsonl`` (its
  dataset root, with ``meta.json``, is the folder above). Lines carry ``state`` (measured joint positions then
  the gripper opening) and ``action`` (commanded joint targets then the gripper command), named by meta.json's
  ``state_names``/``action_names`` as above (what ``dostwins collect --controller joint`` records), at the
  dataset's ``fps``; per-line keys named in meta.json's ``log_signals`` (``{"qd_meas": [joint names]}``) are
  extras (``qd_meas``: measured velocities). Episodes the twin recorded with another controller (end-effector
  states and actions) are read from their ``sim`` key instead: ``sim.qpos`` (measured joints and fingers),
  ``sim.qvel`` (velocities), ``sim.target`` (the joint targets and gripper controls each action became) and
  ``sim.t``; that needs the scene they were recorded in.

Errors are one line naming the file, and the column and row (1 = the first data row; Dexdata: the jsonl line)
at fault: unknown joint names, missing columns, times that do not increase, gaps (a step longer than
:data:`GAP_FACTOR` times the median step), NaN or infinite values.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dexvla.data.errors import DexdataError
from dexvla.data.fsio import BadLine, read_jsonl
from dexvla.data.index import list_jsonl
from dexvla.data.meta import read_meta
from dexvla.data.paths import JSONL_DIR

from ..robots.spec import RobotSpec

if TYPE_CHECKING:
    from ..robots.binding import RobotBinding

GAP_FACTOR = 3.0  # a time step longer than this many median steps is a gap (a lost stretch of the recording)
CMD, MEAS, VEL = "q_cmd", "q_meas", "qd_meas"
LOG_SUFFIXES = (".csv", ".npz", ".jsonl")


class LogError(ValueError):
    """A recording calibration cannot use: one line naming the file (and column and row) at fault."""


@dataclass
class JointLog:
    """One recording at its controller's rate. Columns are the robot's arm joints (model names, arm by arm)
    then, if recorded, one gripper per arm (``gripper``, ``left/gripper``, ...)."""

    t: np.ndarray  # float64[T], seconds, strictly increasing
    q_cmd: np.ndarray  # float64[T, J] commanded targets
    q_meas: np.ndarray  # float64[T, J] measured positions
    names: list[str]  # J column names
    source: str  # the file (and episode) it came from
    n_arm: int  # columns [0, n_arm) are arm joints, the rest grippers
    qd_meas: np.ndarray | None = None  # float64[T, n_arm] measured arm joint velocities, if recorded
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # other signals, [T, k] each
    # the whole physics state where the twin recorded it (``sim.qpos``/``sim.qvel``): objects included, so a
    # replayed segment starts with them where they were (a grasp, a push), not at the scene's layout
    sim_qpos: np.ndarray | None = None  # float64[T, nq]
    sim_qvel: np.ndarray | None = None  # float64[T, nv]

    def __len__(self) -> int:
        return len(self.t)

    @property
    def has_gripper(self) -> bool:
        return len(self.names) > self.n_arm

    @property
    def dt(self) -> float:
        """The median time step (s)."""
        return float(np.median(np.diff(self.t)))

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def slice(self, start: int, stop: int) -> JointLog:
        """Rows [start, stop) as a log of their own."""
        return JointLog(self.t[start:stop], self.q_cmd[start:stop], self.q_meas[start:stop], list(self.names),
                        f"{self.source}[{start}:{stop}]", self.n_arm,
                        None if self.qd_meas is None else self.qd_meas[start:stop],
                        {k: v[start:stop] for k, v in self.extras.items()},
                        None if self.sim_qpos is None else self.sim_qpos[start:stop],
                        None if self.sim_qvel is None else self.sim_qvel[start:stop])


# ---------------------------------------------------------------------------------------------- names
def joint_columns(robot: RobotSpec) -> tuple[list[str], list[str]]:
    """(arm joint names as in the model, gripper column names), arm by arm."""
    joints = [j for arm in robot.arms for j in arm.joints]
    grippers = [_arm_prefix(robot, i) + "gripper" for i in range(len(robot.arms))]
    return joints, grippers


def controller_layout(robot: RobotSpec) -> list[str]:
    """The canonical columns in the order of a ``joint`` controller action / state (arm by arm: its joints, then
    its gripper)."""
    out = []
    for i, arm in enumerate(robot.arms):
        out += list(arm.joints) + [_arm_prefix(robot, i) + "gripper"]
    return out


def controller_names(robot: RobotSpec) -> list[str]:
    """:func:`controller_layout` as the ``joint`` controller names it in datasets (``left/waist``)."""
    out = []
    for i, arm in enumerate(robot.arms):
        p = _arm_prefix(robot, i)
        out += [p + j.split("/")[-1] for j in arm.joints] + [p + "gripper"]
    return out


def _arm_prefix(robot: RobotSpec, arm: int) -> str:
    name = robot.arms[arm].name
    return "" if name == "arm" else f"{name}/"


def name_table(robot: RobotSpec) -> dict[str, str]:
    """Every accepted name of a column -> its canonical name: a joint's model name, the ``joint`` controller's
    name of it (``left/waist``), and the grippers' ``gripper`` / ``left/gripper``."""
    out: dict[str, str] = {}
    for i, arm in enumerate(robot.arms):
        p = _arm_prefix(robot, i)
        for j in arm.joints:
            out[j] = j
            out[p + j.split("/")[-1]] = j
        out[p + "gripper"] = p + "gripper"
    return out


def _unknown(robot: RobotSpec, name: str) -> str:
    joints, grippers = joint_columns(robot)
    return f"no joint {name!r} on {robot.name} (joints: {', '.join(joints)}; grippers: {', '.join(grippers)})"


# ---------------------------------------------------------------------------------------------- checks
def check_times(t: np.ndarray, where: str, row_word: str = "row", rows: list[int] | None = None) -> None:
    """Strictly increasing, finite, without gaps (a step > GAP_FACTOR x the median step)."""
    label = (lambda i: f"{row_word} {rows[i]}") if rows is not None else (lambda i: f"{row_word} {i + 1}")
    if len(t) < 3:
        raise LogError(f"{where}: {len(t)} rows; a log needs at least 3")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise LogError(f"{where}: {label(bad[0])}: column t: {float(t[bad[0]])} is not a finite time")
    dt = np.diff(t)
    back = np.flatnonzero(dt <= 0)
    if back.size:
        i = back[0] + 1
        raise LogError(f"{where}: {label(i)}: column t: time {float(t[i])!r} does not increase (previous row: "
                       f"{float(t[i - 1])!r})")
    med = float(np.median(dt))
    gap = np.flatnonzero(dt > GAP_FACTOR * med)
    if gap.size:
        i = gap[0] + 1
        raise LogError(f"{where}: {label(i)}: column t: a gap of {dt[i - 1]:.4g} s after t={float(t[i - 1])!r} "
                       f"(the median step is {med:.4g} s; steps over {GAP_FACTOR:g}x it are gaps: split the log there)")


def _check_finite(a: np.ndarray, cols: list[str], where: str, row_word: str = "row",
                  rows: list[int] | None = None) -> None:
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        r, c = bad[0]
        row = rows[r] if rows is not None else r + 1
        raise LogError(f"{where}: {row_word} {row}: column {cols[c]}: {float(a[r, c])} (NaN or infinite)")


# ---------------------------------------------------------------------------------------------- columns
def from_columns(columns: dict[str, np.ndarray], robot: RobotSpec, where: str) -> JointLog:
    """A log from named 1-D columns (the CSV / NPZ layout), checked."""
    table = name_table(robot)
    joints, grippers = joint_columns(robot)
    if "t" not in columns:
        raise LogError(f"{where}: missing column 't' (seconds)")
    n = len(columns["t"])
    for k, v in columns.items():
        if v.ndim != 1 or len(v) != n:
            raise LogError(f"{where}: column {k}: {v.shape} values, expected {n} (one per row, like t)")
    found: dict[str, dict[str, str]] = {CMD: {}, MEAS: {}, VEL: {}}
    extras: dict[str, list[str]] = {}
    for col in columns:
        if col == "t":
            continue
        kind, _, name = col.partition(".")
        if kind in found:
            if name not in table:
                raise LogError(f"{where}: column {col}: {_unknown(robot, name)}")
            canon = table[name]
            if canon in found[kind]:
                raise LogError(f"{where}: column {col}: the same joint as column {found[kind][canon]}")
            found[kind][canon] = col
        else:
            extras.setdefault(kind, []).append(col)
    for kind in (CMD, MEAS):
        for j in joints:
            if j not in found[kind]:
                raise LogError(f"{where}: missing column {kind}.{j} (a log needs t, q_cmd.<joint> and "
                               f"q_meas.<joint> for every arm joint of {robot.name}: {', '.join(joints)})")
    grip = [g for g in grippers if g in found[CMD] or g in found[MEAS]]
    for g in grip:
        for kind in (CMD, MEAS):
            if g not in found[kind]:
                raise LogError(f"{where}: missing column {kind}.{g} (a gripper needs both q_cmd.{g} and q_meas.{g})")
    names = joints + grip
    vel = [j for j in joints if j in found[VEL]]
    if vel and len(vel) != len(joints):
        missing = next(j for j in joints if j not in found[VEL])
        raise LogError(f"{where}: missing column {VEL}.{missing} (velocities are all arm joints' or none)")
    t = np.asarray(columns["t"], dtype=np.float64)
    check_times(t, where)
    arrays = {}
    for kind in (CMD, MEAS) + ((VEL,) if vel else ()):
        cols = [found[kind][j] for j in (names if kind != VEL else joints)]
        a = np.stack([np.asarray(columns[c], dtype=np.float64) for c in cols], axis=1)
        _check_finite(a, cols, where)
        arrays[kind] = a
    ex = {}
    for kind, cols in extras.items():
        a = np.stack([np.asarray(columns[c], dtype=np.float64) for c in cols], axis=1)
        _check_finite(a, cols, where)
        ex[kind] = a
    return JointLog(t, arrays[CMD], arrays[MEAS], names, where, len(joints), arrays.get(VEL), ex)


def to_columns(log: JointLog) -> dict[str, np.ndarray]:
    """The log's named columns (the CSV / NPZ layout)."""
    cols = {"t": log.t}
    for kind, a in ((CMD, log.q_cmd), (MEAS, log.q_meas)):
        cols.update({f"{kind}.{n}": a[:, i] for i, n in enumerate(log.names)})
    if log.qd_meas is not None:
        cols.update({f"{VEL}.{n}": log.qd_meas[:, i] for i, n in enumerate(log.names[:log.n_arm])})
    for kind, a in log.extras.items():
        cols.update({f"{kind}.{i}": a[:, i] for i in range(a.shape[1])})
    return cols


def read_csv(path: Path, robot: RobotSpec) -> JointLog:
    where = str(path)
    with open(path, newline="") as f:
        rows = csv.reader(f)
        try:
            header = [h.strip() for h in next(rows)]
        except StopIteration:
            raise LogError(f"{where}: empty file (expected a header line: t,q_cmd.<joint>,...,q_meas.<joint>,...)")
        dup = next((h for h in header if header.count(h) > 1), None)
        if dup is not None:
            raise LogError(f"{where}: column {dup} appears twice in the header")
        if "" in header:
            raise LogError(f"{where}: column {header.index('') + 1} of the header has no name")
        data = []
        for r, row in enumerate(rows, 1):
            if not row or not "".join(row).strip():
                continue
            if len(row) != len(header):
                raise LogError(f"{where}: row {r}: {len(row)} values, the header names {len(header)} columns")
            vals = []
            for c, v in zip(header, row, strict=True):
                try:
                    vals.append(float(v))
                except ValueError:
                    raise LogError(f"{where}: row {r}: column {c}: {v.strip()[:30]!r} is not a number") from None
            data.append(vals)
    a = np.asarray(data, dtype=np.float64).reshape(len(data), len(header))
    return from_columns({h: a[:, i] for i, h in enumerate(header)}, robot, where)


def read_npz(path: Path, robot: RobotSpec) -> JointLog:
    where = str(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            columns = {k: z[k] for k in z.files}
    except ValueError as e:  # object arrays (pickled) are refused; or not an npz at all
        raise LogError(f"{where}: not a plain .npz of numeric columns ({e})") from None
    except (OSError, EOFError) as e:
        raise LogError(f"{where}: not a readable .npz ({e})") from None
    for k, v in columns.items():
        if not np.issubdtype(v.dtype, np.number):
            raise LogError(f"{where}: column {k}: dtype {v.dtype}, expected numbers")
    return from_columns(columns, robot, where)


def write_csv(log: JointLog, path: str | Path) -> Path:
    path = Path(path)
    cols = to_columns(log)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.stack(list(cols.values()), axis=1), delimiter=",", header=",".join(cols), comments="",
               fmt="%.17g")
    return path


def write_npz(log: JointLog, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **to_columns(log))
    return path


# ---------------------------------------------------------------------------------------------- Dexdata
def dataset_root(path: Path) -> Path:
    """The dataset folder of ``path``: itself when it holds ``meta.json``, else (an episode's jsonl) the folder
    above ``jsonl/``."""
    if path.is_dir():
        if not (path / "meta.json").exists():
            raise LogError(f"{path}: not a Dexdata dataset (no meta.json) and not a .csv/.npz/.jsonl log")
        return path
    root = path.parent.parent if path.parent.name == JSONL_DIR else path.parent
    if not (root / "meta.json").exists():
        raise LogError(f"{path}: no meta.json at {root} (an episode lies in <dataset>/{JSONL_DIR}/<episode>.jsonl)")
    return root


def read_dexdata(path: Path, robot: RobotSpec, binding: RobotBinding | None = None) -> list[JointLog]:
    """Every episode of a dataset folder, or the one episode a jsonl path names."""
    root = dataset_root(path)
    try:
        meta = read_meta(root)
    except DexdataError as e:
        raise LogError(str(e)) from None
    assert meta is not None
    if meta.robot is not None and meta.robot != robot.name:
        raise LogError(f"{root / 'meta.json'}: robot: the dataset's robot is {meta.robot!r}, not {robot.name!r}")
    if path.is_dir():
        files = [root / JSONL_DIR / f for f in list_jsonl(root)]
        if not files:
            raise LogError(f"{root}: no episodes in {JSONL_DIR}/")
    else:
        files = [path]
    return [_read_episode(f, meta, robot, binding) for f in files]


def _layout(names: list[str] | None, table: dict[str, str], robot: RobotSpec) -> dict[str, int] | None:
    """Canonical column -> index in a state/action vector, when the names are joint space (every arm joint)."""
    if not names:
        return None
    idx = {table[n]: i for i, n in enumerate(names) if n in table}
    joints, _ = joint_columns(robot)
    return idx if all(j in idx for j in joints) else None


def _read_episode(path: Path, meta: Any, robot: RobotSpec, binding: RobotBinding | None) -> JointLog:
    where = str(path)
    try:
        lines = read_jsonl(path)
    except BadLine as e:
        raise LogError(str(e)) from None
    except OSError as e:
        raise LogError(f"{where}: {e.strerror or e}") from None
    lines = [(i, v) for i, v in lines if isinstance(v, dict) and v.get("is_robot", True)]
    if not lines:
        raise LogError(f"{where}: no robot lines")
    table = name_table(robot)
    joints, grippers = joint_columns(robot)
    s_idx = _layout(meta.state_names, table, robot)
    a_idx = _layout(meta.action_names, table, robot)
    joint_space = s_idx is not None and a_idx is not None and meta.action_meaning == "absolute"
    has_sim = all(isinstance(v.get("sim"), dict) for _i, v in lines)
    nums = [i for i, _v in lines]
    if joint_space:
        grip = [g for g in grippers if g in s_idx and g in a_idx]
        names = joints + grip
        s_cols, a_cols = [s_idx[n] for n in names], [a_idx[n] for n in names]
        q_meas = _vectors(lines, "state", s_cols, where, meta.state_names)
        q_cmd = _vectors(lines, "action", a_cols, where, meta.action_names)
        if has_sim:
            t = np.array([float(v["sim"].get("t", np.nan)) for _i, v in lines])
        else:
            t = np.arange(len(lines)) / float(meta.fps)
        qd = None
        if has_sim and binding is not None:
            qd = np.stack([_sim_vec(v, "qvel", binding.model.nv, where, i) for i, v in lines])
            qd = np.concatenate([qd[:, a.dof] for a in binding.arms], axis=1)
    elif has_sim:
        if binding is None:
            raise LogError(f"{where}: states are not joint positions of {robot.name} ({_names(meta.state_names)}); "
                           f"reading its sim key needs the scene it was recorded in")
        names = joints + grippers
        t, q_cmd, q_meas, qd = _from_sim(lines, binding, where)
    else:
        what = "actions are not absolute" if s_idx is not None and a_idx is not None else \
            f"states/actions are not joint positions of {robot.name} (state_names: {_names(meta.state_names)}; " \
            f"action_names: {_names(meta.action_names)})"
        raise LogError(f"{where}: {what}, and its lines carry no sim key; record joint logs with "
                       f"`dostwins collect --controller joint` or a CSV/NPZ log")
    check_times(t, where, "line", nums)
    cols = [f"state/action {n}" for n in names]
    _check_finite(q_meas, cols, where, "line", nums)
    _check_finite(q_cmd, cols, where, "line", nums)
    extras = {}
    signals = meta.extra.get("log_signals", {})
    if not isinstance(signals, dict):
        raise LogError(f"{dataset_root(path) / 'meta.json'}: log_signals must map a line key to its names")
    for key, sig_names in signals.items():
        k = len(sig_names) if isinstance(sig_names, list) else None
        extras[key] = _vectors(lines, key, list(range(k)) if k else None, where, sig_names)
        _check_finite(extras[key], [f"{key}[{c}]" for c in range(extras[key].shape[1])], where, "line", nums)
    if qd is None and VEL in extras and extras[VEL].shape[1] == len(joints):
        qd = extras.pop(VEL)
    sim_qpos = sim_qvel = None
    if has_sim and binding is not None:
        m = binding.model
        sim_qpos = np.stack([_sim_vec(v, "qpos", m.nq, where, i) for i, v in lines])
        sim_qvel = np.stack([_sim_vec(v, "qvel", m.nv, where, i) for i, v in lines])
    return JointLog(t, q_cmd, q_meas, names, where, len(joints), qd, extras, sim_qpos, sim_qvel)


def _names(names: list[str] | None) -> str:
    return ", ".join(names) if names else "none in meta.json"


def _vectors(lines: list[tuple[int, dict]], key: str, cols: list[int] | None, where: str,
             names: list[str] | None) -> np.ndarray:
    out = []
    for i, v in lines:
        x = v.get(key)
        if not isinstance(x, list) or (cols is not None and len(x) < max(cols) + 1):
            n = len(names) if names else "?"
            raise LogError(f"{where}:{i}: {key} must be a list of {n} numbers (named in meta.json), got "
                           f"{str(x)[:40]}")
        try:
            row = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise LogError(f"{where}:{i}: {key} holds something that is not a number") from None
        out.append(row if cols is None else row[cols])
    try:
        return np.stack(out)
    except ValueError:
        raise LogError(f"{where}: {key} changes length between lines") from None


def _sim_vec(v: dict, key: str, n: int, where: str, line: int) -> np.ndarray:
    x = v["sim"].get(key)
    if not isinstance(x, list) or len(x) != n:
        have = len(x) if isinstance(x, list) else "no"
        raise LogError(f"{where}:{line}: sim.{key} has {have} values, the scene's model {n}: pass the scene the "
                       f"episode was recorded in (--scene)")
    return np.asarray(x, dtype=np.float64)


def _from_sim(lines: list[tuple[int, dict]], binding: RobotBinding,
              where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    m = binding.model
    t, cmd, meas, vel = [], [], [], []
    n_target = sum(a.n + len(a.grip_actuators) for a in binding.arms)
    for i, v in lines:
        qpos = _sim_vec(v, "qpos", m.nq, where, i)
        qvel = _sim_vec(v, "qvel", m.nv, where, i)
        target = v["sim"].get("target")
        if not isinstance(target, list) or len(target) != n_target:
            raise LogError(f"{where}:{i}: sim.target must hold {n_target} values (the arm targets and gripper "
                           f"controls of the step), got {str(target)[:40]}")
        target = np.asarray(target, dtype=np.float64)
        tm = v["sim"].get("t")
        t.append(float(tm) if isinstance(tm, (int, float)) and not isinstance(tm, bool) else math.nan)
        arm_q = np.concatenate([qpos[a.qpos] for a in binding.arms])
        n_arm = len(arm_q)
        opening, command = [], []
        g0 = n_arm
        for a in binding.arms:
            frac = (qpos[a.finger_qpos] - a.finger_closed) / (a.finger_open - a.finger_closed)
            opening.append(float(np.clip(frac.mean(), 0.0, 1.0)))
            k = len(a.grip_actuators)
            c = (target[g0: g0 + k] - a.grip_closed) / (a.grip_open - a.grip_closed)
            command.append(float(np.mean(c)))
            g0 += k
        meas.append(np.r_[arm_q, opening])
        cmd.append(np.r_[target[:n_arm], command])
        vel.append(np.concatenate([qvel[a.dof] for a in binding.arms]))
    return np.asarray(t), np.asarray(cmd), np.asarray(meas), np.asarray(vel)


# ---------------------------------------------------------------------------------------------- any
def read_log(path: str | Path, robot: RobotSpec, binding: RobotBinding | None = None) -> list[JointLog]:
    """The logs at ``path``: a .csv or .npz log (one), a Dexdata episode's .jsonl (one) or a dataset folder
    (one per episode). ``binding`` (the scene's robot) is needed only for episodes read from their ``sim`` key."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such log file or dataset")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return [read_csv(path, robot)]
    if suffix == ".npz":
        return [read_npz(path, robot)]
    if path.is_dir() or suffix == ".jsonl":
        return read_dexdata(path, robot, binding)
    raise LogError(f"{path}: not a log (accepted: .csv, .npz, a Dexdata episode .jsonl or dataset folder)")


def read_logs(paths: list[str | Path], robot: RobotSpec, binding: RobotBinding | None = None) -> list[JointLog]:
    out = []
    for p in paths:
        out += read_log(p, robot, binding)
    if not out:
        raise LogError("no logs given")
    names = out[0].names
    for log in out[1:]:
        if log.names[:log.n_arm] != names[:out[0].n_arm]:
            raise LogError(f"{log.source}: its joints differ from {out[0].source}'s")
    return out
