"""Splats bound to the bodies of a compiled MuJoCo model.

A :class:`SplatBinding` holds one flat splat set in *body-local* coordinates plus, per gaussian, the id of
the body it moves with (0 = MuJoCo's world body: the static background). Posing it at body poses
``xpos`` (nbody, 3) and ``xquat`` (nbody, 4) -- MuJoCo's ``data.xpos`` / ``data.xquat``: body-frame
origins and orientations in the world, quaternions (w, x, y, z) -- maps each gaussian into the world:

    mean  = xpos[b] + R(xquat[b]) @ mean_local
    quat  = xquat[b] * quat_local                  (Hamilton product, wxyz)
    sh    = rotate_sh(sh_local, R(xquat[b]))       (view-dependent colour turns with the body)

Scales and opacities do not change. The arrays stay flat (one concatenated local set and a body index
per gaussian) so a GPU kernel can apply the same transform from the same buffers; on the CPU the work is
vectorised per body group (numpy GEMMs), batched over worlds by :meth:`SplatBinding.posed_batch`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np

from .sh import band_slice, sh_rotation
from .splats import SplatError, Splats, quat_matrices

if TYPE_CHECKING:  # posing splats needs no MuJoCo; only resolving body names does
    import mujoco


class BindingError(SplatError):
    """A binding names a body the model lacks, or its labels / poses have the wrong shape."""


@dataclass(frozen=True)
class PosedSplats:
    """Splats of W worlds posed at once: every array is (W, N, ...), gaussians in the binding's order.

    ``scales`` and ``opacities`` are read-only broadcast views of the shared local values (no copy);
    ``body_ids`` (N,) is the same for every world.
    """

    means: np.ndarray      # (W, N, 3) float32, world frame
    quats: np.ndarray      # (W, N, 4) float32, unit wxyz, world frame
    scales: np.ndarray     # (W, N, 3) float32 (broadcast view)
    opacities: np.ndarray  # (W, N) float32 (broadcast view)
    sh: np.ndarray         # (W, N, K, 3) float32, rotated into the world frame
    body_ids: np.ndarray   # (N,) int32

    def world(self, w: int) -> Splats:
        """World ``w`` as a :class:`Splats` (copies)."""
        return Splats(self.means[w], self.quats[w], self.scales[w], self.opacities[w], self.sh[w])


@dataclass
class SplatBinding:
    """One splat set whose gaussians each move with a body of a compiled model.

    ``local`` holds the gaussians in their body's frame; ``body_ids`` (N,) the body each one is bound to
    (0 = world / static background); ``body_names`` the model's body names (index = body id), which fixes
    ``nbody``. Build one with :meth:`from_groups` (splats already in body frames) or :meth:`from_world`
    (splats captured in the world frame with per-gaussian labels). Treat the arrays as read-only: the
    binding keeps a body-sorted copy for posing.
    """

    local: Splats
    body_ids: np.ndarray
    body_names: tuple[str, ...]
    _plan: "_Plan" = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.body_ids = _check_labels(self.body_ids, len(self.local), len(self.body_names))
        self.body_names = tuple(self.body_names)
        self._plan = _Plan.of(self.local, self.body_ids)

    # ---- construction ----------------------------------------------------------------------------

    @classmethod
    def from_groups(cls, model: mujoco.MjModel, groups: Sequence[tuple[str | int, Splats]]) -> "SplatBinding":
        """A binding from ``(body name or id, splats in that body's frame)`` pairs, concatenated in order.

        The world body is id 0 (name ``"world"``). SH degrees are padded to the highest among the groups.
        """
        if not groups:
            raise BindingError("a binding needs at least one (body, splats) group")
        names = body_names(model)
        ids, parts = [], []
        for body, splats in groups:
            if not isinstance(splats, Splats):
                raise BindingError(f"group for body {body!r}: expected Splats, got {type(splats).__name__}")
            b = resolve_body(model, body)
            ids.append(np.full(len(splats), b, np.int32))
            parts.append(splats)
        return cls(Splats.concat(parts), np.concatenate(ids), names)

    @classmethod
    def from_world(cls, model: mujoco.MjModel, data: mujoco.MjData, splats: Splats,
                   labels: np.ndarray) -> "SplatBinding":
        """A binding from world-frame ``splats`` captured at the configuration in ``data``.

        ``data`` must be posed (``mj_forward`` or a step after the last change of qpos) so that
        ``data.xpos`` / ``data.xquat`` are the body poses at capture; ``labels`` (N,) are integer body ids,
        0 for the static background. Each gaussian is mapped into its body's frame, so posing the binding
        at the same ``data`` gives back ``splats``. Gaussian order is kept.
        """
        names = body_names(model)
        ids = _check_labels(labels, len(splats), len(names))
        xpos, xquat = _check_poses(np.asarray(data.xpos)[None], np.asarray(data.xquat)[None], len(names))
        inv_pos, inv_quat = _invert_poses(xpos, xquat)
        local = _Plan.of(splats, ids).pose(inv_pos, inv_quat)
        return cls(Splats(local.means[0], local.quats[0], splats.scales, splats.opacities, local.sh[0]), ids, names)

    # ---- posing ----------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.local)

    @property
    def nbody(self) -> int:
        return len(self.body_names)

    def group_sizes(self) -> dict[str, int]:
        """Gaussians per bound body, by body name (bodies without gaussians left out)."""
        counts = np.bincount(self.body_ids, minlength=self.nbody)
        return {self.body_names[b]: int(c) for b, c in enumerate(counts) if c}

    def posed(self, xpos: np.ndarray, xquat: np.ndarray) -> Splats:
        """The splats in the world frame at body poses ``xpos`` (nbody, 3) and ``xquat`` (nbody, 4) wxyz."""
        xpos, xquat = np.asarray(xpos), np.asarray(xquat)
        if xpos.ndim != 2 or xquat.ndim != 2:
            raise BindingError(f"posed takes xpos ({self.nbody}, 3) and xquat ({self.nbody}, 4); got "
                               f"{xpos.shape} and {xquat.shape} (use posed_batch for many worlds)")
        return self.posed_batch(xpos[None], xquat[None]).world(0)

    def posed_batch(self, xpos: np.ndarray, xquat: np.ndarray) -> PosedSplats:
        """The splats of W worlds at body poses ``xpos`` (W, nbody, 3) and ``xquat`` (W, nbody, 4) wxyz."""
        xpos, xquat = _check_poses(xpos, xquat, self.nbody)
        return self._plan.pose(xpos, xquat)


# ---- bodies and labels ---------------------------------------------------------------------------

def body_names(model: mujoco.MjModel) -> tuple[str, ...]:
    """The model's body names by id (unnamed bodies get ``""``; body 0 is ``"world"``)."""
    import mujoco

    return tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(model.nbody))


def resolve_body(model: mujoco.MjModel, body: str | int) -> int:
    """The id of ``body`` (a name or an id) in ``model``; BindingError when the model has no such body."""
    if isinstance(body, (int, np.integer)) and not isinstance(body, bool):
        if not 0 <= int(body) < model.nbody:
            raise BindingError(f"body id {int(body)} is out of range: the model has {model.nbody} bodies "
                               f"(ids 0..{model.nbody - 1})")
        return int(body)
    if isinstance(body, str):
        import mujoco

        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if b < 0:
            known = [n for n in body_names(model) if n]
            shown = ", ".join(known[:20]) + (", ..." if len(known) > 20 else "")
            raise BindingError(f"unknown body {body!r}; the model's bodies are: {shown}")
        return b
    raise BindingError(f"a body is a name or an integer id, got {type(body).__name__} {body!r}")


def _check_labels(labels: np.ndarray, n: int, nbody: int) -> np.ndarray:
    """``labels`` as an (n,) int32 array of body ids in [0, nbody), or BindingError saying what is wrong."""
    a = np.asarray(labels)
    if a.ndim != 1 or len(a) != n:
        raise BindingError(f"labels must be one body id per gaussian, shape ({n},); got shape {a.shape}")
    if n and not np.issubdtype(a.dtype, np.integer):
        raise BindingError(f"labels must be integer body ids, got dtype {a.dtype}")
    bad = (a < 0) | (a >= nbody)
    if bad.any():
        wrong = np.unique(a[bad])
        raise BindingError(f"labels name bodies the model does not have: {wrong[:10].tolist()} "
                           f"({int(bad.sum())} gaussians; valid ids are 0..{nbody - 1}, 0 = world)")
    return np.ascontiguousarray(a, dtype=np.int32)


def _check_poses(xpos: np.ndarray, xquat: np.ndarray, nbody: int) -> tuple[np.ndarray, np.ndarray]:
    """(W, nbody, 3) positions and (W, nbody, 4) unit wxyz quaternions as float64."""
    xpos = np.asarray(xpos, dtype=np.float64)
    xquat = np.asarray(xquat, dtype=np.float64)
    if xpos.ndim != 3 or xpos.shape[1:] != (nbody, 3):
        raise BindingError(f"xpos must be (W, {nbody}, 3), got {xpos.shape}")
    if xquat.shape != xpos.shape[:2] + (4,):
        raise BindingError(f"xquat must be ({xpos.shape[0]}, {nbody}, 4) wxyz, got {xquat.shape}")
    norm = np.linalg.norm(xquat, axis=-1, keepdims=True)
    if not np.all(np.isfinite(xpos)) or not np.all(np.isfinite(norm)) or norm.min(initial=1.0) <= 0:
        raise BindingError("xpos / xquat must be finite with non-zero quaternions")
    return xpos, xquat / norm


def _invert_poses(xpos: np.ndarray, xquat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse poses (world -> body): position -R^T p and the conjugate quaternion."""
    R = quat_matrices(xquat)
    inv_pos = -np.einsum("wbji,wbj->wbi", R, xpos)
    return inv_pos, xquat * np.array([1.0, -1.0, -1.0, -1.0])


# ---- the transform -------------------------------------------------------------------------------

def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products a * b of wxyz quaternions, broadcast over leading dims (float64)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _rotate_bands(D: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """(W, n, 2l+1, 3): one band's coefficients ``coeffs`` (n, 2l+1, 3) times each world's ``D`` (W, 2l+1, 2l+1)."""
    return np.tensordot(D, coeffs.astype(np.float64), axes=([2], [1])).transpose(0, 2, 1, 3)  # one GEMM


@dataclass(frozen=True)
class _Plan:
    """The splats reordered so that each body's gaussians are contiguous, for slice-wise transforms.

    ``groups`` are (body id, slice into ``ordered``); ``restore`` puts results back in the order of
    ``source`` (None when that order already groups gaussians by body).
    """

    source: Splats
    ordered: Splats
    body_ids: np.ndarray
    groups: tuple[tuple[int, slice], ...]
    restore: np.ndarray | None

    @staticmethod
    def of(splats: Splats, body_ids: np.ndarray) -> "_Plan":
        order = np.argsort(body_ids, kind="stable")
        in_order = bool(np.all(order == np.arange(len(order))))
        ordered = splats if in_order else splats.subset(order)
        sorted_ids = body_ids[order]
        bodies, starts = np.unique(sorted_ids, return_index=True)
        ends = np.append(starts[1:], len(sorted_ids))
        groups = tuple((int(b), slice(int(a), int(e))) for b, a, e in zip(bodies, starts, ends))
        return _Plan(splats, ordered, body_ids, groups, None if in_order else np.argsort(order))

    def pose(self, pos: np.ndarray, quat: np.ndarray) -> PosedSplats:
        """Each group moved by its body's pose in every world: pos (W, nbody, 3), quat (W, nbody, 4) wxyz."""
        splats = self.ordered
        nworld, n, k = len(pos), len(splats), splats.sh.shape[1]
        degree = splats.sh_degree
        R = quat_matrices(quat)  # (W, nbody, 3, 3)
        bands = sh_rotation(R, degree)[1:] if degree else []
        means = np.empty((nworld, n, 3), np.float32)
        quats = np.empty((nworld, n, 4), np.float32)
        sh = np.empty((nworld, n, k, 3), np.float32)
        sh[:, :, 0] = splats.sh[None, :, 0]  # the DC term does not turn
        for b, idx in self.groups:
            means[:, idx] = pos[:, b, None, :] + splats.means[idx].astype(np.float64) @ R[:, b].transpose(0, 2, 1)
            q = quat_mul(quat[:, b, None, :], splats.quats[idx][None])
            quats[:, idx] = q / np.linalg.norm(q, axis=-1, keepdims=True)
            for deg, D in enumerate(bands, start=1):
                band = band_slice(deg)
                sh[:, idx, band] = _rotate_bands(D[:, b], splats.sh[idx, band])
        if self.restore is not None:
            means, quats, sh = (np.take(a, self.restore, axis=1) for a in (means, quats, sh))
        return PosedSplats(means, quats, np.broadcast_to(self.source.scales, (nworld, n, 3)),
                           np.broadcast_to(self.source.opacities, (nworld, n)), sh, self.body_ids)
