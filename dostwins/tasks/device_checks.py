"""Task success and progress as Warp kernels: every world of a MuJoCo Warp batch judged on its device.

A task that can be judged on the device returns a :class:`DeviceCheck` from ``Task.device_check(env)``: the
bodies, sites and thresholds its kernel reads (taken from the task's class constants, the ones its host
``success``/``progress`` use, so the two cannot drift apart), the names of its progress columns (the host
``progress`` keys, in order) and the contact groups it asks about. Every check kernel has one signature: a
:class:`CheckInputs` (the task's bodies, sites, qpos addresses and thresholds; the device's qpos, body and site
positions, contact groups and the task's memory) in, ``success_out`` (nworld) int and ``progress_out`` (nworld,
nprogress) float out.

Contacts reach a check through ``touch``, which :func:`contact_touch` fills from MJWarp's contact list: group ``k``
is the robot bodies whose names ``DeviceCheck.groups[k]`` accepts (by default one group, every robot body: the
host's ``Scene.held``). Poses are read as they are after the control step's last physics step with kinematics and
collision brought up to the final state (as the host's ``update_poses`` and ``mj_collision`` do), in float32, so a
world exactly on a threshold may be judged the other way than on the host.

A task that tracks events within a control step (push_buttons' presses, sampled at 200 Hz) also has a sample
kernel, launched after each sampled chunk of physics steps: ``(qadr, value, qpos_in) -> memory_out``, the world's
memory (its presses so far), which ``DeviceCheck.memory(env)`` writes from the host task's state at a reset.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import warp as wp

from ..robots.spec import ROBOT_PREFIX


def _any_robot_body(name: str) -> bool:
    return True


@dataclass(frozen=True)
class DeviceCheck:
    kernel: Any  # a warp kernel of the signature in the module docstring
    bodies: tuple[int, ...]
    sites: tuple[int, ...]
    values: tuple[float, ...]
    progress: tuple[str, ...]  # the progress columns: the host ``progress`` keys, in order
    groups: tuple[Callable[[str], bool], ...] = field(default=(_any_robot_body,))  # over robot body names
    qadr: tuple[int, ...] = ()  # qpos addresses the kernels read
    sample_kernel: Any = None  # a warp kernel run after each sampled chunk of physics (events), or None
    memory: Callable[[Any], list[int]] | None = None  # a TwinEnv -> its world's memory row (the task's state)
    memory_size: int = 0

    def body_groups(self, body_names: list[str]) -> list[list[int]]:
        """(nbody, ngroup): 1 where a body is a robot body of that group."""
        return [[int(n.startswith(ROBOT_PREFIX) and g(n)) for g in self.groups] for n in body_names]


@wp.struct
class CheckInputs:
    """What a check kernel reads: the task's ids and thresholds (its ``DeviceCheck``) and the device state."""

    body: wp.array(dtype=int)  # the task's bodies
    site: wp.array(dtype=int)  # its sites
    qadr: wp.array(dtype=int)  # its qpos addresses
    value: wp.array(dtype=float)  # its thresholds
    qpos: wp.array2d(dtype=float)  # (nworld, nq)
    xpos: wp.array2d(dtype=wp.vec3)  # (nworld, nbody)
    site_xpos: wp.array2d(dtype=wp.vec3)  # (nworld, nsite)
    touch: wp.array3d(dtype=int)  # (nworld, nbody, ngroup): 1 where the body touches a robot body of the group
    memory: wp.array2d(dtype=int)  # (nworld, nmemory): what the task tracks through an episode


@wp.kernel
def contact_touch(
    # Model:
    geom_bodyid: wp.array[int],
    body_group: wp.array2d[int],
    # Data in:
    nacon_in: wp.array[int],
    contact_geom_in: wp.array[wp.vec2i],
    contact_worldid_in: wp.array[int],
    # Data out:
    touch_out: wp.array3d[int],
) -> None:
    c = wp.tid()
    if c >= nacon_in[0]:
        return
    w = contact_worldid_in[c]
    g = contact_geom_in[c]
    b0 = geom_bodyid[g[0]]
    b1 = geom_bodyid[g[1]]
    for k in range(body_group.shape[1]):
        if body_group[b1, k] != 0:
            touch_out[w, b0, k] = 1
        if body_group[b0, k] != 0:
            touch_out[w, b1, k] = 1


@wp.func
def _flag(x: bool) -> float:
    if x:
        return 1.0
    return 0.0


@wp.func
def _xy_dist(a: wp.vec3, b: wp.vec3) -> float:
    return wp.sqrt((a[0] - b[0]) * (a[0] - b[0]) + (a[1] - b[1]) * (a[1] - b[1]))


@wp.kernel
def pick_cube_check(
    # Check and data in:
    c: CheckInputs,
    # Data out:
    success_out: wp.array[int],
    progress_out: wp.array2d[float],
) -> None:
    # body: cube; site: the tool; value: lifted z, lifted-1cm z, reach distance
    w = wp.tid()
    cube = c.xpos[w, c.body[0]]
    lifted = cube[2] > c.value[0]
    progress_out[w, 0] = _flag(wp.length(c.site_xpos[w, c.site[0]] - cube) < c.value[2])
    progress_out[w, 1] = _flag(cube[2] > c.value[1])
    progress_out[w, 2] = _flag(lifted)
    success_out[w] = int(lifted)


@wp.kernel
def stack_cube_check(
    # Check and data in:
    c: CheckInputs,
    # Data out:
    success_out: wp.array[int],
    progress_out: wp.array2d[float],
) -> None:
    # body: cube_a (top), cube_b; value: stack xy tolerance, stack dz low, high, cube_a's lifted z
    w = wp.tid()
    a = c.xpos[w, c.body[0]]
    b = c.xpos[w, c.body[1]]
    dz = a[2] - b[2]
    stacked = _xy_dist(a, b) < c.value[0] and dz > c.value[1] and dz < c.value[2]
    released = stacked and c.touch[w, c.body[0], 0] == 0
    progress_out[w, 0] = _flag(a[2] > c.value[3] or stacked)
    progress_out[w, 1] = _flag(stacked)
    progress_out[w, 2] = _flag(released)
    success_out[w] = int(released)


@wp.kernel
def fruits_in_basket_check(
    # Check and data in:
    c: CheckInputs,
    # Data out:
    success_out: wp.array[int],
    progress_out: wp.array2d[float],
) -> None:
    # body: basket, then the fruits; value: the inside's half-size, the rim's height above the basket's origin
    w = wp.tid()
    basket = c.xpos[w, c.body[0]]
    nfruit = c.body.shape[0] - 1
    inside_n = float(0.0)
    ok = bool(True)
    for k in range(nfruit):
        p = c.xpos[w, c.body[k + 1]]
        inside = wp.abs(p[0] - basket[0]) < c.value[0] and wp.abs(p[1] - basket[1]) < c.value[0]
        inside = inside and p[2] < basket[2] + c.value[1]
        progress_out[w, k + 1] = _flag(inside)
        if inside:
            inside_n += 1.0
        if not inside or c.touch[w, c.body[k + 1], 0] != 0:
            ok = False
    progress_out[w, 0] = inside_n / float(nfruit)
    success_out[w] = int(ok)


@wp.func
def _on_mark(p: wp.vec3, m: wp.vec3, tol: float, settled_z: float) -> bool:
    return _xy_dist(p, m) < tol and p[2] < settled_z


@wp.kernel
def set_plates_check(
    # Check and data in:
    c: CheckInputs,
    # Data out:
    success_out: wp.array[int],
    progress_out: wp.array2d[float],
) -> None:
    # body: plate_a, plate_b, mark_a, mark_b; value: xy tolerance, plate_a's and plate_b's settled z
    w = wp.tid()
    pa = c.xpos[w, c.body[0]]
    pb = c.xpos[w, c.body[1]]
    ma = c.xpos[w, c.body[2]]
    mb = c.xpos[w, c.body[3]]
    straight = _xy_dist(pa, ma) + _xy_dist(pb, mb)
    crossed = _xy_dist(pa, mb) + _xy_dist(pb, ma)
    m_of_a = ma
    m_of_b = mb
    if straight > crossed:  # the nearest pairing, as the host's assignment
        m_of_a = mb
        m_of_b = ma
    on_a = _on_mark(pa, m_of_a, c.value[0], c.value[1])
    on_b = _on_mark(pb, m_of_b, c.value[0], c.value[2])
    progress_out[w, 0] = 0.5 * (_flag(on_a) + _flag(on_b))
    done = on_a and on_b and c.touch[w, c.body[0], 0] == 0 and c.touch[w, c.body[1], 0] == 0
    success_out[w] = int(done)


@wp.kernel
def aloha_handover_check(
    # Check and data in:
    c: CheckInputs,
    # Data out:
    success_out: wp.array[int],
    progress_out: wp.array2d[float],
) -> None:
    # body: bar; groups: 0 the left arm's bodies, 1 the others; value: success lifted z, right-lift z
    w = wp.tid()
    z = c.xpos[w, c.body[0]][2]
    left = c.touch[w, c.body[0], 0] != 0
    right = c.touch[w, c.body[0], 1] != 0
    left_only = left and not right and z > c.value[0]
    progress_out[w, 0] = _flag(right and z > c.value[1])
    progress_out[w, 1] = _flag(left and right)
    progress_out[w, 2] = _flag(left_only)
    success_out[w] = int(left_only)


PRESS_SLOTS = 8  # presses kept per world (more are counted; success needs exactly the three asked for)


def push_buttons_memory_size(nbuttons: int) -> int:
    """The length of a push_buttons world's memory row (the layout :func:`push_buttons_sample` and
    :func:`push_buttons_check` read): each button's colour (``nbuttons``), the order asked (3), the buttons' down
    flags (``nbuttons``), the number of presses (1), the presses' colours (:data:`PRESS_SLOTS`)."""
    return 2 * nbuttons + 4 + PRESS_SLOTS


@wp.kernel
def push_buttons_sample(
    # Check:
    qadr: wp.array[int],
    value: wp.array[float],
    # Data in:
    qpos_in: wp.array2d[float],
    # Data out:
    memory_out: wp.array2d[int],
) -> None:
    # qadr: the buttons' joints; value: the pressed and released depths; memory: colour of each button (nb),
    # the order asked (3), down flags (nb), the number of presses, then the presses' colours
    w = wp.tid()
    nb = qadr.shape[0]
    down_at = nb + 3
    count_at = 2 * nb + 3
    for b in range(nb):
        d = qpos_in[w, qadr[b]]
        if memory_out[w, down_at + b] == 0 and d < value[0]:
            memory_out[w, down_at + b] = 1
            k = memory_out[w, count_at]
            if k < memory_out.shape[1] - count_at - 1:
                memory_out[w, count_at + 1 + k] = memory_out[w, b]
            memory_out[w, count_at] = k + 1
        elif memory_out[w, down_at + b] != 0 and d > value[1]:
            memory_out[w, down_at + b] = 0


@wp.kernel
def push_buttons_check(
    # Check and data in:
    c: CheckInputs,
    # Data out:
    success_out: wp.array[int],
    progress_out: wp.array2d[float],
) -> None:
    w = wp.tid()
    nb = c.qadr.shape[0]
    count_at = 2 * nb + 3
    n = c.memory[w, count_at]
    correct = int(0)
    for k in range(wp.min(n, 3)):
        if correct == k and c.memory[w, count_at + 1 + k] == c.memory[w, nb + k]:
            correct = k + 1
    progress_out[w, 0] = float(correct) / 3.0
    progress_out[w, 1] = _flag(n > correct)
    success_out[w] = int(n == 3 and correct == 3)
