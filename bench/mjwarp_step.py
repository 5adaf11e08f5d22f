"""Batched physics on MuJoCo Warp: world-steps/s of a twin's control step against raw ``mujoco_warp.step``.

    python bench/mjwarp_step.py --task pick_cube --worlds 1024 8192 32768 --out results_mjwarp_step.json

For each world count, the same model (the task's scene with its robot, joint controller, contacts on; each
world's object moved by a few centimetres so worlds differ):

1. raw: ``put_model``/``put_data`` with ``nworld``, one control period (the scene's physics steps per control step)
   of ``mujoco_warp.step`` captured as a CUDA graph and replayed, as MJWarp's docs tell users to run it;
2. ours: :class:`dostwins.sim.mjwarp.WarpPhysics` stepping the same worlds: per control period the targets issued
   from a device array, then the delay-schedule kernel and ``step`` per physics step, captured as one graph;
3. env: the whole control step on the device (:class:`dostwins.sim.device_step.DeviceStep`): the joint controller
   on a device array of actions, the drive, the physics steps, kinematics and collision at the final state, the
   task's success/progress kernel, the state and the episode clock, one graph (the issue's "env step vs raw");
   then the same with the ``ee_abs`` controller (the IK's kernels, :mod:`dostwins.sim.device_ik`, in every step);
4. ``--batch-worlds``: the whole :class:`dostwins.sim.TwinBatch` step (host sync of every world, the task's
   success and progress, the joint controller) at smaller counts, and a lone ``TwinEnv`` on MuJoCo C for scale.

world-steps/s = worlds x physics steps / second (GPU synchronised after each timed period).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

DEVICE = "cuda"


def _jitter(d: Any, env: Any, n: int, rng: np.random.Generator) -> None:  # noqa: ANN401 - warp Data, a TwinEnv
    q = d.qpos.numpy()
    for name, ob in env.scene.objects.items():
        if ob.qpos is not None and not ob.spec.fixed:
            q[:, ob.qpos: ob.qpos + 2] += rng.uniform(-0.03, 0.03, (n, 2)).astype(np.float32)
    d.qpos.assign(q)


def _timed(run: Any, periods: int, sync: Any) -> float:  # noqa: ANN401
    run()  # compiles the kernels
    run()  # captures the graph
    sync()
    t = time.perf_counter()
    for _ in range(periods):
        run()
    sync()
    return time.perf_counter() - t


def bench_physics(task: str, n: int, periods: int, nconmax: int, njmax: int) -> dict[str, Any]:
    import mujoco_warp as mjw
    import warp as wp

    from dostwins.env import TwinEnv
    from dostwins.sim.mjwarp import WarpPhysics

    env = TwinEnv(task, render=False, controller="joint")
    env.reset(seed=0)
    S = env.substeps
    rng = np.random.default_rng(0)
    dev = wp.get_device(DEVICE)
    sync = wp.synchronize_device
    # raw MJWarp, the documented way: graph-captured steps
    m = mjw.put_model(env.model)
    d = mjw.put_data(env.model, env.data, nworld=n, nconmax=nconmax, njmax=njmax)
    _jitter(d, env, n, rng)
    mjw.step(m, d)
    sync()
    with wp.ScopedCapture(dev) as cap:
        for _ in range(S):
            mjw.step(m, d)
    raw_s = _timed(lambda: wp.capture_launch(cap.graph), periods, sync)
    del m, d
    # ours: the twin's physics with its drive schedule
    phys = WarpPhysics([env] * n, device=DEVICE, nconmax=nconmax, njmax=njmax, host_book=False)
    _jitter(phys.d, env, n, rng)
    hold = env.data.ctrl[env.drive.actuators].astype(np.float32)
    targets = wp.array(np.tile(hold, (n, 1)), dtype=float, device=dev)

    def ours() -> None:
        phys.issue_device(targets)
        phys.advance(S)

    ours()
    ours_s = _timed(ours, periods, sync)
    ncon = int(phys.d.nacon.numpy()[0]) if hasattr(phys.d, "nacon") else None
    # the whole env step on the device, holding the home pose (the step's launches do not depend on the actions)
    from dostwins.sim.device_step import DeviceStep

    env_step = DeviceStep(phys)
    actions = wp.array(np.tile(env.controller.state(env.data), (n, 1)), dtype=float, device=dev)
    env_s = _timed(lambda: env_step.step(actions), periods, sync)
    env_step = phys = None  # freed before the next batch of worlds is put on the device
    # the same with the ee_abs controller: the tool pose held, the IK's kernels in every step
    ee = TwinEnv(task, render=False, controller="ee_abs")
    ee.reset(seed=0)
    phys = WarpPhysics([ee] * n, device=DEVICE, nconmax=nconmax, njmax=njmax, host_book=False)
    _jitter(phys.d, ee, n, rng)
    ee_step = DeviceStep(phys)
    actions = wp.array(np.tile(ee.controller.state(ee.data), (n, 1)), dtype=float, device=dev)
    ee_s = _timed(lambda: ee_step.step(actions), periods, sync)
    steps = n * S * periods
    return {"worlds": n, "physics_steps_per_period": S, "periods": periods, "raw_world_steps_per_s": steps / raw_s,
            "ours_world_steps_per_s": steps / ours_s, "ours_vs_raw": raw_s / ours_s,
            "env_world_steps_per_s": steps / env_s, "env_vs_raw": raw_s / env_s,
            "env_ee_abs_world_steps_per_s": steps / ee_s, "env_ee_abs_vs_raw": raw_s / ee_s, "contacts_last": ncon}


def bench_batch(task: str, n: int, periods: int) -> dict[str, Any]:
    import warp as wp

    from dostwins.env import TwinEnv
    from dostwins.sim import TwinBatch

    batch = TwinBatch(task, n, backend="mjwarp", device=DEVICE, render=False, controller="joint")
    batch.reset({i: i for i in range(n)})
    actions = {i: batch.worlds[i].controller.state(batch.worlds[i].data) for i in range(n)}  # hold still
    step = lambda: batch.step(actions)  # noqa: E731
    s = _timed(step, periods, wp.synchronize_device)
    lone = TwinEnv(task, render=False, controller="joint")
    lone.reset(seed=0)
    a = lone.controller.state(lone.data)
    t = time.perf_counter()
    for _ in range(periods):
        lone.step(a)
    cpu_s = time.perf_counter() - t
    S = lone.substeps
    return {"worlds": n, "periods": periods, "batch_control_steps_per_s": n * periods / s,
            "batch_world_steps_per_s": n * S * periods / s, "cpu_twin_control_steps_per_s": periods / cpu_s,
            "batch_vs_one_cpu_twin": (n * periods / s) / (periods / cpu_s)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="pick_cube")
    ap.add_argument("--worlds", type=int, nargs="+", default=[1024, 8192, 32768])
    ap.add_argument("--batch-worlds", type=int, nargs="*", default=[256, 1024])
    ap.add_argument("--periods", type=int, default=20, help="control periods timed per figure")
    ap.add_argument("--nconmax", type=int, default=None, help="contacts per world (default the backend's)")
    ap.add_argument("--njmax", type=int, default=None, help="constraint rows per world (default the backend's)")
    ap.add_argument("--device", default="cuda", help="Warp device (cpu: a quick check of the script, not a figure)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    global DEVICE
    DEVICE = args.device
    import mujoco_warp
    import warp as wp

    from dostwins.sim.mjwarp import NCONMAX, NJMAX

    from dostwins.render.raster import init_warp

    init_warp()
    res: dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M"), "device": wp.get_device(DEVICE).name,
                           "python": platform.python_version(), "warp": wp.__version__,
                           "mujoco_warp": getattr(mujoco_warp, "__version__", "?"), "task": args.task,
                           "physics": [], "batch": []}
    for n in args.worlds:
        r = bench_physics(args.task, n, args.periods, args.nconmax or NCONMAX, args.njmax or NJMAX)
        res["physics"].append(r)
        if args.out:  # after every figure: a run cut short keeps what it measured
            args.out.write_text(json.dumps(res, indent=2))
        print(f"{n} worlds: raw mjwarp {r['raw_world_steps_per_s'] / 1e6:.2f}M world-steps/s, ours "
              f"{r['ours_world_steps_per_s'] / 1e6:.2f}M ({r['ours_vs_raw']:.3f}x raw), whole env step "
              f"{r['env_world_steps_per_s'] / 1e6:.2f}M ({r['env_vs_raw']:.3f}x raw), with ee_abs "
              f"{r['env_ee_abs_world_steps_per_s'] / 1e6:.2f}M ({r['env_ee_abs_vs_raw']:.3f}x raw)", flush=True)
    for n in args.batch_worlds:
        r = bench_batch(args.task, n, max(3, args.periods // 4))
        res["batch"].append(r)
        if args.out:
            args.out.write_text(json.dumps(res, indent=2))
        print(f"TwinBatch {n} worlds: {r['batch_control_steps_per_s']:.0f} control steps/s "
              f"({r['batch_world_steps_per_s'] / 1e6:.2f}M world-steps/s), one CPU twin "
              f"{r['cpu_twin_control_steps_per_s']:.0f}/s: {r['batch_vs_one_cpu_twin']:.1f}x", flush=True)
    if args.out:
        args.out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
