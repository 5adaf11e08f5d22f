"""Warp kernels of the batched joint drive: targets issued at control steps, applied per physics step after
each world's calibrated delay (the schedule of :class:`dostwins.robots.drive.JointDrive`, on the device).

Each world keeps a ring of the targets it issued with the physics step each falls due (-1: empty slot) and a
clock of physics steps. Before every physics step the newest target that has fallen due is written into the
drive's actuator controls; one that has not yet is left pending. Both kernels run inside a captured CUDA graph.
"""

from __future__ import annotations

import warp as wp


@wp.kernel
def issue_targets(
    # Data in:
    targets_in: wp.array2d[float],
    issue_in: wp.array[int],
    tick_in: wp.array[int],
    delay_in: wp.array[int],
    # Out:
    ring_out: wp.array3d[float],
    ring_due_out: wp.array2d[int],
    ring_head_out: wp.array[int],
) -> None:
    worldid = wp.tid()
    if issue_in[worldid] == 0:
        return
    nslot = ring_due_out.shape[1]
    slot = ring_head_out[worldid] % nslot
    for j in range(targets_in.shape[1]):
        ring_out[worldid, slot, j] = targets_in[worldid, j]
    ring_due_out[worldid, slot] = tick_in[worldid] + delay_in[worldid]
    ring_head_out[worldid] = ring_head_out[worldid] + 1


@wp.kernel
def apply_due_targets(
    # Data in:
    actuators_in: wp.array[int],
    ring_in: wp.array3d[float],
    ring_due_in: wp.array2d[int],
    # Data out:
    tick_out: wp.array[int],
    ctrl_out: wp.array2d[float],
) -> None:
    worldid = wp.tid()
    tick = tick_out[worldid]
    best = int(-1)
    best_due = int(-1)
    for slot in range(ring_due_in.shape[1]):
        due = ring_due_in[worldid, slot]
        if due >= 0 and due <= tick and due > best_due:
            best = slot
            best_due = due
    if best >= 0:
        for j in range(actuators_in.shape[0]):
            ctrl_out[worldid, actuators_in[j]] = ring_in[worldid, best, j]
    tick_out[worldid] = tick + 1
