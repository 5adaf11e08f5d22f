"""Control steps and task checks on the mjwarp device (Warp's CPU device here): the device's success and progress
against the host task's at every step of expert episodes, and DeviceStep's whole step against TwinBatch.step."""

from __future__ import annotations

import numpy as np
import pytest

from dostwins.sim import TwinBatch
from dostwins.sim.device_step import DeviceJudge, DeviceStep
from dostwins.tasks.batched_expert import ExpertBatch

pytestmark = pytest.mark.xdist_group("mjwarp")  # one worker compiles and caches the kernels


def _batch(task: str, worlds: int = 2, device: str = "cpu", controller: str = "joint", **kw) -> TwinBatch:
    return TwinBatch(task, worlds, backend="mjwarp", device=device, render=False, controller=controller, **kw)


def _experts(batch: TwinBatch, seeds: list[int]) -> ExpertBatch:
    batch.reset(dict(enumerate(seeds)))
    ex = ExpertBatch(batch.worlds)
    for i in range(len(seeds)):
        ex.begin(i)
    return ex


# set_plates' 150-step episodes and fruits_in_basket's mesh kernels take tens of seconds on a CPU: slow here; so does
# push_buttons' (~40 s), whose check kernel the default suite runs in test_device_step_matches_the_batch_step
@pytest.mark.parametrize("task", ["pick_cube", "stack_cube", "aloha_handover",
                                  pytest.param("push_buttons", marks=pytest.mark.slow),
                                  pytest.param("set_plates", marks=pytest.mark.slow),
                                  pytest.param("fruits_in_basket", marks=pytest.mark.slow)])
def test_device_checks_agree_with_the_host_task(task):
    """Through whole expert episodes (free motion, grasp, carry, release), the device's success and every progress
    column equal the host task's at every control step, on the same state (push_buttons: its presses as the host
    counted them; its sample kernel is tested through DeviceStep)."""
    assert_checks_agree(task)


def assert_checks_agree(task: str, device: str = "cpu") -> None:
    seeds = [5, 6]
    batch = _batch(task, len(seeds), device)
    ex = _experts(batch, seeds)
    judge = DeviceJudge(batch.physics)
    assert judge.check.progress == tuple(batch.worlds[0].task.progress(batch.worlds[0]))
    live, seen, done = set(range(len(seeds))), set(), [False] * len(seeds)
    for _ in range(batch.worlds[0].task.horizon):
        if not live:
            break
        actions, failed = ex.act(sorted(live))
        assert not failed
        out = batch.step(actions)
        judge.remember(out)  # a task's events as the host tracked them (push_buttons' presses)
        success, progress = judge.judge()
        for i, (_obs, _r, term, trunc, info) in out.items():
            host = np.array(list(info["progress"].values()), dtype=np.float32)  # the device's float32
            assert success[i] == info["success"], f"{task} world {i} step {info['steps']}: success"
            np.testing.assert_array_equal(progress[i], host, err_msg=f"{task} world {i} step {info['steps']}")
            seen.update((k, v) for k, v in zip(judge.check.progress, host))
            done[i] = info["success"]
            if term or trunc:
                live.discard(i)
    assert all(done), f"{task}: the experts should succeed"
    # the episodes passed through both values of every progress flag (the check saw them change), but the one an
    # expert never raises (test_push_buttons_wrong_presses_on_the_device checks it)
    for name in judge.check.progress:
        if (task, name) != ("push_buttons", "wrong_press"):
            assert {v for k, v in seen if k == name} >= {0.0, 1.0}, f"{task}: progress {name!r} never changed"


def test_push_buttons_wrong_presses_on_the_device():
    """Press histories no expert makes (a wrong first press, a right one then a wrong one, the three right then one
    more, none): the device's success and progress equal the host task's for each."""
    batch = _batch("push_buttons", 1)
    batch.reset({0: 3})
    env, judge = batch.worlds[0], DeviceJudge(batch.physics)
    task = env.task
    order = task.order
    others = [c for c in task.COLORS if c != order[0]]
    for presses in ([others[0]], [order[0], others[0] if others[0] != order[1] else others[1]], [*order, order[0]],
                    [], list(order)):
        task.presses = list(presses)
        judge.remember([0])
        success, progress = judge.judge()
        host = np.float32(list(task.progress(env).values()))
        assert success[0] == task.success(env) and np.array_equal(progress[0], host), presses
    assert success[0]  # the last history is the order asked


@pytest.mark.parametrize(("task", "controller"), [("pick_cube", "joint"), ("push_buttons", "joint"),
                                                  ("pick_cube", "ee_abs"), ("pick_cube", "ee_delta"),
                                                  pytest.param("aloha_handover", "ee_abs", marks=pytest.mark.slow)])
def test_device_step_matches_the_batch_step(task, controller):
    """The same expert actions through DeviceStep (all on the device) and TwinBatch.step (host controller, task and
    bookkeeping): the same states to float32 rounding, success and progress at every step, the episode clock and
    done; push_buttons' presses counted by its sample kernel within the control steps; the end-effector controllers
    with the IK in kernels (the host's BatchedIK: float64) within 1e-5. ALOHA's ee_abs: success, clock and done at
    every step, states within 1e-4 but for steps where the right arm's solve does not converge in its 20
    iterations and the two part (measured: 11 of 79 steps, joints by up to 3e-3 rad, a near-gimbal-lock roll by
    0.03) before they meet again; progress is not compared there (it follows the parted states)."""
    if task == "aloha_handover":
        assert_step_matches(task, controller=controller, atol=1e-4, parted=(0.2, 0.05))
    else:
        assert_step_matches(task, controller=controller)


def assert_step_matches(task: str = "pick_cube", device: str = "cpu", controller: str = "joint",
                        atol: float = 1e-5, parted: tuple[float, float] | None = None) -> None:
    """``parted``: (the share of steps whose states may differ by more than ``atol``, the most they may differ)."""
    seeds = [5, 6]
    ref = _batch(task, len(seeds), device, controller)
    ex = _experts(ref, seeds)
    ds = DeviceStep(_batch(task, len(seeds), device, controller).physics)
    r = ds.reset(dict(enumerate(seeds)))
    np.testing.assert_allclose(r.state.numpy(), [w.controller.state(w.data) for w in ref.worlds], rtol=0,
                               atol=0 if controller == "joint" else 1e-5)
    assert ds.progress_names == tuple(ref.worlds[0].task.progress(ref.worlds[0]))
    apart = []
    for k in range(1, ref.worlds[0].task.horizon + 1):
        actions, _ = ex.act([0, 1])
        out = ref.step(actions)
        r = ds.step(np.stack([actions[0], actions[1]]))
        got, want = r.state.numpy(), np.array([out[i][0]["state"] for i in (0, 1)])
        if parted is None:
            np.testing.assert_allclose(got, want, rtol=0, atol=atol, err_msg=f"{controller} step {k}")
        else:
            apart.append(float(np.abs(got - want).max()))
        np.testing.assert_array_equal(r.success.numpy(), [out[i][4]["success"] for i in (0, 1)])
        if parted is None:
            np.testing.assert_array_equal(r.progress.numpy(), np.float32([list(out[i][4]["progress"].values())
                                                                          for i in (0, 1)]))
        np.testing.assert_array_equal(r.steps.numpy(), [k, k])
        np.testing.assert_array_equal(r.done.numpy(), r.success.numpy())
        if r.success.numpy().all():
            break
    assert r.success.numpy().all() and 15 < k < ref.worlds[0].task.horizon
    if parted is not None:
        apart = np.array(apart)
        assert (apart > atol).mean() <= parted[0] and apart.max() <= parted[1], apart
    assert ds.replay.graphs, "the step was never replayed from a graph"


def test_invalid_actions_resets_and_the_horizon():
    """A NaN action is not applied: that world holds its targets and is flagged invalid and done, the other world
    steps on; a reset restarts one world's clock alone; a world reaching the horizon is done."""
    ds = DeviceStep(_batch("pick_cube", 2).physics, horizon=5)
    r = ds.reset({0: 1, 1: 2})
    hold = r.state.numpy().copy()
    moved = hold.copy()
    moved[:, 0] += 0.3
    bad = moved.copy()
    bad[1, 2] = np.nan
    r = ds.step(bad)
    assert r.invalid.numpy().tolist() == [0, 1] and r.done.numpy().tolist() == [0, 1]
    q = r.state.numpy()
    assert q[0, 0] - hold[0, 0] > 0.01  # world 0 follows its new target
    assert abs(q[1, 0] - hold[1, 0]) < 2e-3  # world 1 held its home targets
    for _ in range(3):
        r = ds.step(moved)
    assert r.steps.numpy().tolist() == [4, 4]
    r = ds.reset({1: 3})
    assert r.steps.numpy().tolist() == [4, 0] and r.invalid.numpy().tolist() == [0, 0]
    r = ds.step(moved)  # world 0's fifth step: the horizon
    assert r.done.numpy().tolist() == [1, 0] and r.success.numpy().tolist() == [0, 0]


def test_ee_delta_moves_its_commanded_pose_on_the_device():
    """ee_delta's commanded tool poses live on the device: a reset reads the host controller's, a delta moves them
    (as the host's ee_targets: the host controller stepped alike agrees), a NaN action leaves them and the targets
    as they were."""
    ds = DeviceStep(_batch("pick_cube", 2, controller="ee_delta").physics)
    ref = _batch("pick_cube", 2, controller="ee_delta")
    ref.reset({0: 1, 1: 2})
    ds.reset({0: 1, 1: 2})
    start = ds.controller.pos.numpy().copy()
    np.testing.assert_allclose(start[:, 0], [w.controller.internal_state()[0][:3] for w in ref.worlds], atol=1e-6)
    act = np.zeros((2, 7), np.float32)
    act[:, 6] = 1.0
    act[:, 0] = 0.02
    act[1, 3] = np.nan
    targets = ds.targets.numpy().copy()
    r = ds.step(act)
    ref.step({0: act[0]})
    moved = ds.controller.pos.numpy()
    np.testing.assert_allclose(moved[0, 0], ref.worlds[0].controller.internal_state()[0][:3], atol=1e-5)
    assert abs(moved[0, 0, 0] - start[0, 0, 0] - 0.02) < 1e-6  # the measured pose sat within max_lag: no pull back
    np.testing.assert_array_equal(moved[1], start[1])
    np.testing.assert_array_equal(ds.targets.numpy()[1], targets[1])
    assert r.invalid.numpy().tolist() == [0, 1]


def test_what_device_steps_refuse():
    ds = DeviceStep(_batch("pick_cube", 2).physics)
    with pytest.raises(ValueError, match=r"actions of shape \(2, 7\), expected \(2, 8\)"):
        ds.step(np.zeros((2, 7), np.float32))
