"""The mjwarp backend on Warp's CPU device: world 0 of a batch against MuJoCo C, the delay schedule against the
host drive's, per-world resets and layouts. Few worlds, short horizons (MJWarp on a CPU steps ~100x slower than
MuJoCo C); tests/dostwins/sim/test_mjwarp_gpu.py runs every task's full episode on a GPU."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from dostwins.sim import TwinBatch

from .parity import assert_parity, batch_episodes, cpu_episode, phase_errors

pytestmark = pytest.mark.xdist_group("mjwarp")  # one worker compiles and caches the kernels


def _batch(task: str, worlds: int = 2, **kw) -> TwinBatch:
    return TwinBatch(task, worlds, backend="mjwarp", device="cpu", render=False, **kw)


TASKS = ["pick_cube", "stack_cube", "fruits_in_basket", "set_plates", "push_buttons", "aloha_handover"]


# fruits_in_basket's 240-step episode and its mesh kernels cost ~25 s on a cold CPU: slow here, always on the GPU
@pytest.mark.parametrize("task", [pytest.param(t, marks=pytest.mark.slow) if t == "fruits_in_basket" else t
                                  for t in TASKS])
def test_expert_episode_matches_mujoco_c(task):
    """Every task's whole expert episode (reach, grasp, carry, place) as world 0 of a batch against a lone twin
    on MuJoCo C, within the phase tolerances of tests/dostwins/sim/parity.py; pick_cube with a second world."""
    seeds = [5, 6] if task == "pick_cube" else [5]
    got = batch_episodes(_batch(task, len(seeds), controller="joint"), seeds)
    for seed, g in zip(seeds, got, strict=True):
        ref = cpu_episode(task, seed, controller="joint")
        assert ref.success and ref.touched.any() and len(ref.arm) > 20
        assert_parity(ref, g, task, f"{task} seed {seed}")


def test_delayed_drive_and_the_host_schedule_agree(tmp_path: Path):
    """With a calibrated delay longer than a control period (64 physics steps of 50), each target reaches the
    actuators on the device when it falls due: after control step k the controls are step k-1's targets (k-1
    fell due 14 steps before the period ended, k not yet), and the arm tracks MuJoCo C's delayed drive."""
    src = (Path(__file__).parents[3] / "calibration/panda/menagerie.toml").read_text()
    cal = tmp_path / "slow_drive.toml"
    cal.write_text(src.replace("delay_s = 0.0", "delay_s = 0.127"))
    batch = _batch("pick_cube", 1, controller="joint", calibration=cal)
    w = batch.worlds[0]
    assert w.drive.delay_steps == 64 and w.substeps == 50
    batch.reset({0: 2})
    acts = w.drive.actuators
    held = w.data.ctrl[acts].copy()  # the reset's hold targets
    ex, issued = w.expert(), []
    for k in range(5):
        batch.step({0: ex.act(w)})
        issued.append(np.concatenate(w.last_targets))
        device = batch.physics.d.ctrl.numpy()[0][acts]
        expect = held if k == 0 else issued[k - 1]
        np.testing.assert_allclose(device, expect.astype(np.float32), atol=1e-6, err_msg=f"control step {k}")
        step, pending = w.drive.schedule()  # the host's book of the same schedule
        assert [at - step for at, _c in pending] == [14]
    ref = cpu_episode("pick_cube", 2, steps=6, controller="joint", calibration=cal)
    got = batch_episodes(_batch("pick_cube", 1, controller="joint", calibration=cal), [2], steps=6)[0]
    assert phase_errors(ref, got)["free"][0] < 2e-3


def test_reset_of_one_world_leaves_the_others_untouched():
    """Resetting world 1 mid-episode (a reset mask) does not move world 0: its trajectory equals the one of a
    batch where nothing was reset; and world 1 restarts from its seed's layout with nothing carried over."""
    runs = []
    for reset_mid in (False, True):
        batch = _batch("stack_cube", controller="joint")
        batch.reset({0: 1, 1: 2})
        experts = [w.expert() for w in batch.worlds]
        traj = []
        for k in range(8):
            if reset_mid and k == 4:
                batch.reset({1: 9})
                experts[1] = batch.worlds[1].expert()
            batch.step({i: experts[i].act(batch.worlds[i]) for i in (0, 1)})
            traj.append(batch.worlds[0].data.qpos.copy())
        runs.append((np.array(traj), batch))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    fresh = _batch("stack_cube", 1, controller="joint")
    fresh.reset({0: 9})
    ex = fresh.worlds[0].expert()
    moved = runs[1][1].worlds[1]
    for _ in range(4):
        fresh.step({0: ex.act(fresh.worlds[0])})
    np.testing.assert_allclose(moved.data.qpos, fresh.worlds[0].data.qpos, atol=1e-4)


def test_layouts_are_per_world_on_the_device():
    batch = _batch("set_plates", controller="joint")
    batch.reset({0: 1, 1: 2})
    rgba = batch.physics.m.geom_rgba.numpy()
    pos = batch.physics.m.body_pos.numpy()
    for i in (0, 1):
        np.testing.assert_array_equal(rgba[i], batch.worlds[i].model.geom_rgba.astype(np.float32))
        np.testing.assert_array_equal(pos[i], batch.worlds[i].model.body_pos.astype(np.float32))
    assert not np.array_equal(pos[0], pos[1])


def test_support_says_what_mjwarp_lacks(capsys):
    from dostwins.cli import main as dostwins_main
    from dostwins.sim.support import mjwarp_refusal, mjwarp_support

    pgs = mujoco.MjModel.from_xml_string('<mujoco><option solver="PGS"/><worldbody><body><freejoint/>'
                                         '<geom size="0.1"/></body></worldbody></mujoco>')
    assert "PGS" in (mjwarp_refusal(pgs) or "")
    assert mjwarp_support("pick_cube") == "yes (success and progress judged on the device too: DeviceStep)"
    assert dostwins_main(["tasks", "-v"]) == 0
    out = capsys.readouterr().out
    assert out.count("mjwarp backend: yes") == 6 and out.count("judged on the device too") == 6


def test_a_drive_per_world_from_calibration_files(tmp_path: Path):
    """Worlds built with their own calibration files keep their own gains and delays on the device: each world
    tracks a lone twin with its file, and the stiffer and the softer drive end in different places."""
    src = (Path(__file__).parents[3] / "calibration/panda/menagerie.toml").read_text()
    soft = tmp_path / "soft.toml"
    soft.write_text(src.replace("kp = 4500.0", "kp = 900.0").replace("kv = 450.0", "kv = 90.0")
                    .replace("delay_s = 0.0", "delay_s = 0.03"))
    cals = [Path(__file__).parents[3] / "calibration/panda/menagerie.toml", soft]
    batch = _batch("pick_cube", 2, controller="joint", calibration=cals)
    assert "actuator_gainprm" in batch.physics.batched and "actuator_biasprm" in batch.physics.batched
    got = batch_episodes(batch, [3, 3], steps=8)
    for cal, g in zip(cals, got, strict=True):
        ref = cpu_episode("pick_cube", 3, steps=8, controller="joint", calibration=cal)
        assert phase_errors(ref, g)["free"][0] < 1e-4, cal
    assert np.abs(got[0].arm - got[1].arm).max() > 1e-3
    with pytest.raises(ValueError, match="TwinBatch.calibration: 2 files for 3 worlds"):
        _batch("pick_cube", 3, calibration=cals)


@pytest.mark.parametrize("controller", ["ee_abs", "ee_delta"])
def test_end_effector_ik_of_all_worlds_in_one_solve(controller):
    """With mjwarp the worlds' IK is one BatchedIK solve: every world's joint targets equal its own controller's
    solve (the per-world path) to float rounding through an expert's reach and grasp; a world whose action is bad
    fails alone (isolate) and the others' targets are still solved."""
    from dostwins.tasks.batched_expert import ExpertBatch

    one = _batch("pick_cube", 2, controller=controller)
    each = _batch("pick_cube", 2, controller=controller)
    assert one.ik is not None and TwinBatch("pick_cube", 2, render=False, controller=controller).ik is None
    each.ik = None  # every world's own controller solves its IK
    one.reset({0: 5, 1: 6})
    each.reset({0: 5, 1: 6})
    experts = ExpertBatch(one.worlds)
    experts.begin(0)
    experts.begin(1)
    for _ in range(30):
        actions, _ = experts.act([0, 1])
        one.step(actions)
        each.step(actions)
        for i in (0, 1):
            np.testing.assert_allclose(one.worlds[i].last_targets[0], each.worlds[i].last_targets[0], atol=1e-9)
            np.testing.assert_array_equal(one.worlds[i].last_targets[1], each.worlds[i].last_targets[1])
    assert np.abs(one.worlds[0].last_targets[0] - one.worlds[1].last_targets[0]).max() > 1e-3  # worlds differ
    before = one.worlds[1].last_targets
    bad = {0: actions[0], 1: np.full_like(actions[1], np.nan)}
    out = one.step(bad, isolate=True)
    assert list(out) == [0] and "NaN" in str(one.failed[1]) and one.worlds[1].last_targets is before
