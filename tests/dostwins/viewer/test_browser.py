"""The viewer in a real browser (headless Chromium, one per module: see conftest.py): playback draws the
robot and follows the timeline, live mode plays a policy served over HTTP, teleoperation moves the arm and
records a valid Dexdata episode."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

from dexvla.data.validate import validate
from dexvla.serve.scripted import ScriptedPolicy, ScriptedSpec
from dexvla.serve.server import PolicyServer, ServeConfig
from dostwins.viewer.app import ViewerOptions, open_viewer

from ..helpers import wait_for
from .conftest import SIZE, connect, project

H, W = 150, 200  # browser renders the tests ask for
# one xdist worker runs them all (make test: --dist loadgroup), one after another in one Chromium: two software-
# rendered browsers at once on a 2-core machine starve each other's frames (clicks and drags then time out)
pytestmark = pytest.mark.xdist_group("browser")


@pytest.fixture
def playback(episode_dataset):
    v = open_viewer(episode_dataset / "jsonl" / "ep_000000.jsonl", ViewerOptions(port=0))
    yield v
    v.close()


def test_playback_draws_the_robot_and_follows_the_timeline(playback, browser, tmp_path):
    v = playback
    page, client = connect(v, browser, tmp_path, "playback")
    assert (tmp_path / "playback.png").stat().st_size > 10_000
    cam = dict(wxyz=client.camera.wxyz, position=client.camera.position, fov=client.camera.fov)
    drawn = client.get_render(H, W, **cam, timeout=60)
    robot = v.scene.robot_bodies()
    v.scene.set_visible(robot, False)
    empty = client.get_render(H, W, **cam, timeout=60)
    v.scene.set_visible(robot, True)
    changed = np.abs(drawn.astype(int) - empty.astype(int)).max(axis=2) > 30
    assert changed.sum() > 200, "the robot's meshes changed no pixels"
    # where the robot's links project, the browser drew the robot
    uv = np.round(project(client, v.env.data.xpos[robot], H, W)).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    assert inside.sum() >= 5
    hit = [changed[max(0, y - 2): y + 3, max(0, x - 2): x + 3].any() for x, y in uv[inside]]
    assert np.mean(hit) >= 0.7, (uv[inside], hit)
    ys, xs = np.nonzero(changed)  # ... and nowhere far from them
    assert xs.min() > uv[inside, 0].min() - 60 and xs.max() < uv[inside, 0].max() + 60
    # the timeline, moved in the browser (the slider's keyboard: End = last step), poses the twin there
    before = v.scene.poses()["robot:link7"]
    page.get_by_role("slider").first.focus()
    page.keyboard.press("End")
    last = v.panel.source.steps - 1
    wait_for(lambda: v.panel.timeline.t == last, 20, "the timeline to reach the last step")
    after = v.scene.poses()["robot:link7"]
    assert np.linalg.norm(after[0] - before[0]) > 0.05
    assert np.allclose(after[0], v.env.data.xpos[v.env.model.body("robot/link7").id])
    sim = v.panel.source.rec.sim[last]
    assert np.allclose(v.env.data.qpos, sim["qpos"])  # the recorded state
    assert v.panel.plots[0].handle.series[1]["points"]["filter"] == (last,)  # plot cursors at the step
    page.get_by_role("button", name="Prev").click()
    wait_for(lambda: v.panel.timeline.t == last - 1, 20, "Prev")
    page.close()
    assert not v.worker.errors


HOLD = {"state_dim": 7, "horizon": 4, "rate": 0.004, "gripper_dims": [6], "gripper": 1.0, "cameras": ["front", "wrist"],
        "camera_size": [SIZE.height, SIZE.width], "controller": "ee_abs"}


def test_live_mode_plays_a_policy(browser, tmp_path):
    server = PolicyServer(ScriptedPolicy(ScriptedSpec(**HOLD)), ServeConfig(host="127.0.0.1", port=0)).start()
    v = open_viewer("pick_cube", ViewerOptions(port=0, policy=server.url))
    try:
        panel = v.panel
        assert panel.env.views["front"][1] == SIZE  # the twin the policy's /v1/info asks for
        page, _client = connect(v, browser)
        tool0 = v.env.data.site_xpos[v.env.scene.binding.arms[0].site].copy()
        page.get_by_role("button", name="Play").click()
        wait_for(lambda: panel.steps >= 6, 60, "live steps to advance")
        # the same button, relabelled Pause by the server; under load the page may still show Play: one toggle
        page.get_by_role("button", name=re.compile(r"^(Pause|Play)$")).click()
        wait_for(lambda: not v.worker.ticking, 10, "pause")
        n = panel.steps
        assert panel.latency_ms is not None and panel.latency_ms > 0
        assert "policy latency" in panel.status.content and "ms" in panel.status.content
        tool = v.env.data.site_xpos[v.env.scene.binding.arms[0].site]
        assert np.linalg.norm(tool - tool0) > 0.005  # the scripted policy moves the tool
        page.get_by_role("button", name="Step").click()
        wait_for(lambda: panel.steps == n + 1, 20, "one step")
        box = page.locator("label", has_text="prompt").locator("xpath=ancestor::div[2]//input")  # viser's label
        box.fill("pick up the red cube now")  # does not point at its input
        box.press("Enter")
        wait_for(lambda: panel.prompt.value == "pick up the red cube now", 10, "the prompt")
        page.get_by_role("button", name="Reset").click()
        wait_for(lambda: panel.steps == 0, 20, "reset")
        page.close()
        assert not v.worker.errors
    finally:
        v.close()
        server.shutdown()


def test_teleop_moves_the_arm_and_records_dexdata(browser, tmp_path):
    out = tmp_path / "teleop"
    v = open_viewer("pick_cube", ViewerOptions(port=0, size=SIZE, record=out))
    try:
        panel = v.panel
        page, _client = connect(v, browser)
        page.get_by_role("button", name="Record").click()
        wait_for(lambda: panel.recording is not None, 10, "recording to start")
        pos, quat = v.worker.call(panel.tool_world)
        goal = pos + np.array([0.06, -0.05, -0.08])
        v.worker.call(lambda: panel.move_tool(goal, quat))  # what a gizmo drag hands the worker
        wait_for(lambda: np.linalg.norm(v.worker.call(panel.tool_world)[0] - goal) < 0.01, 30, "the arm to follow")
        page.get_by_role("button", name="Close gripper").click()
        wait_for(lambda: panel.grip[0] == 0.0, 10, "the gripper command")
        wait_for(lambda: len(panel.recording["lines"]) >= 12, 30, "steps recorded")
        page.get_by_role("button", name="Stop recording").click()
        wait_for(lambda: panel.written, 20, "the episode to be written")
        page.close()
        assert not v.worker.errors
    finally:
        v.close()
    rep = validate(out, deep=True, progress=False)
    assert rep.ok and rep.episodes == 1, rep.problems
    from dostwins.replay.episode import load_episode

    rec = load_episode(out / "jsonl" / "ep_000000.jsonl")
    assert rec.has_sim and rec.record["controller"] == "joint" and rec.meta.action_meaning == "absolute"
    assert rec.action[-1, -1] == 0.0 and rec.action[0, -1] == 1.0  # the gripper closed while recording
    assert np.linalg.norm(np.subtract(rec.sim[-1]["ee"][0][:3], rec.sim[0]["ee"][0][:3])) > 0.05  # the tool moved


def test_dragging_the_gizmo_in_the_browser_moves_the_arm(browser):
    """A mouse drag on one of the gizmo's arrows, in the page: the browser moves the gizmo, the server gets its new
    pose, the twin's IK takes the arm there."""
    import threading

    from dostwins.geometry import quat_to_mat

    v = open_viewer("pick_cube", ViewerOptions(port=0, size=SIZE))
    try:
        panel = v.panel
        page, client = connect(v, browser)
        pos, quat = v.worker.call(panel.tool_world)
        want = pos + np.array([0.5, 0.35, 0.3])  # the tool seen from the front, above, aside
        applied = threading.Event()

        @client.camera.on_update
        def _reported(cam) -> None:  # noqa: ANN001 - the page reports the camera it draws with
            if np.allclose(cam.position, want, atol=1e-3):
                applied.set()

        client.camera.position = want
        client.camera.look_at = pos
        assert applied.wait(30), "the page never drew from the camera it was given"
        time.sleep(1.0)  # and a frame or two more (SwiftShader draws a few per second)
        h, w = 480, 640  # the page's viewport
        R = quat_to_mat(np.asarray(quat))
        start = np.asarray(panel.gizmo.position, np.float64)
        moved = np.zeros(3)
        grabs = [(axis, frac) for frac in (0.75, 0.55, 0.9) for axis in range(3)]
        for axis, frac in grabs:  # an arrow the camera sees end on, or a miss under load: the next grab
            p0, p1 = project(client, np.stack([start + R[:, axis] * 0.18 * frac, start + R[:, axis] * 0.18]), h, w)
            step = (p1 - p0) / max(np.linalg.norm(p1 - p0), 1e-9) * 6.0
            page.mouse.move(*p0)
            time.sleep(0.8)  # hovering first: the page picks the arrow under the pointer on a frame
            page.mouse.down()
            for i in range(1, 11):
                page.mouse.move(*(p0 + i * step))
                time.sleep(0.08)  # a drag at a hand's pace: the page handles each move on a frame
            page.mouse.up()
            try:
                wait_for(lambda: np.linalg.norm(np.asarray(panel.gizmo.position) - start) > 0.02, 10, "the gizmo")
            except AssertionError:
                continue
            moved = np.asarray(panel.gizmo.position, np.float64) - start
            break
        assert np.linalg.norm(moved) > 0.02, "no drag on any of the gizmo's arrows moved it"
        goal = start + moved
        wait_for(lambda: np.linalg.norm(v.worker.call(panel.tool_world)[0] - goal) < 0.01, 30, "the arm to follow")
        page.close()
        assert not v.worker.errors
    finally:
        v.close()
