"""Where a dataset's dims go in the model's padded action (and state) vector: its arm layout.

The hybrid action space of ``model.action_dim`` slots (16 by default) has one half per arm, as Dexbotic's hybrid
arm models use it: the first half is the left (or only) arm, the second half the right arm, each arm's dims (6 or 7
of pose or joints, then its gripper) from the start of its half. So single-arm data (7 dims, or 8 for a 7-DoF arm)
fills slots 0-6 (0-7), and dual-arm data (ALOHA: 2 x 7) fills 0-6 and 8-14; the slots left over are padding that
carries no loss (:class:`~dexvla.data.transforms.PadDims` records them in the sample's dim mask).

The arms are read from ``meta.json``: the ``<arm>/`` prefixes of the names (``left/x``, ``right/gripper``: what a
twin's controllers write), else names ending in ``gripper`` closing each arm, else the gripper dims
(``non_delta_dims``) closing each arm, else the dim count (14 or 16 split into two arms, anything else one arm). A
layout that does not fit one arm per half falls back to the first slots.
"""

from __future__ import annotations

from typing import Sequence

from .errors import DexdataError

DUAL_ARM_DIMS = (14, 16)  # dim counts read as two arms when nothing else tells (2 x (6 + 1), 2 x (7 + 1))


def arm_sizes(dim: int, names: Sequence[str] = (), grippers: Sequence[int] = ()) -> list[int]:
    """The dims of each arm, in order (they sum to ``dim``), from the vector's ``names`` (used when there is one per
    dim) or its gripper dims."""
    if dim == 0:
        return []
    if len(names) == dim:
        if any("/" in n for n in names):
            return _runs([n.rsplit("/", 1)[0] if "/" in n else "" for n in names])
        ends = [i for i, n in enumerate(names) if n.lower().endswith("gripper")]
        if ends:
            return _split_after(ends, dim)
    ends = sorted(g for g in grippers if 0 <= g < dim)
    if ends:
        return _split_after(ends, dim)
    return [dim // 2, dim // 2] if dim in DUAL_ARM_DIMS else [dim]


def _runs(keys: list[str]) -> list[int]:
    """Lengths of the runs of equal consecutive keys."""
    sizes = [1]
    for a, b in zip(keys, keys[1:]):
        if a == b:
            sizes[-1] += 1
        else:
            sizes.append(1)
    return sizes


def _split_after(ends: list[int], dim: int) -> list[int]:
    """Arm sizes when each arm ends at one of ``ends`` (the dims after the last end join the last arm)."""
    sizes, start = [], 0
    for end in ends:
        sizes.append(end + 1 - start)
        start = end + 1
    if start < dim:
        if sizes:
            sizes[-1] += dim - start
        else:
            sizes.append(dim - start)
    return sizes


def hybrid_slots(sizes: Sequence[int], width: int) -> list[int]:
    """The slots of a ``width``-slot vector that arms of ``sizes`` dims fill: one arm from slot 0, two arms from the
    start of each half; any other layout (more arms, an arm wider than its half) the first slots. A DexdataError
    when the dims do not fit at all."""
    dim = sum(sizes)
    if dim > width:
        raise DexdataError("PadDims", f"{dim} dims do not fit the model's {width} (model.action_dim)")
    half = width // 2
    if len(sizes) == 2 and max(sizes) <= half:
        return list(range(sizes[0])) + list(range(half, half + sizes[1]))
    return list(range(dim))


def dataset_slots(dim: int, width: int, names: Sequence[str] = (), grippers: Sequence[int] = ()) -> list[int]:
    """:func:`hybrid_slots` of the arms :func:`arm_sizes` reads from a vector's names and gripper dims."""
    return hybrid_slots(arm_sizes(dim, names, grippers), width)


def describe_slots(slots: Sequence[int]) -> str:
    """Slots as ranges, e.g. ``0-6, 8-14``."""
    parts: list[list[int]] = []
    for s in slots:
        if parts and s == parts[-1][1] + 1:
            parts[-1][1] = s
        else:
            parts.append([s, s])
    return ", ".join(f"{a}-{b}" if b > a else str(a) for a, b in parts) or "none"
