"""Viewer smoothness (issue 15): scene updates per second, server side, of a 7-DoF arm (the Panda in pick_cube)
with two 224x224 camera views, while a headless Chromium is connected and drawing the scene.

    .venv/bin/python bench/viewer.py [--seconds 8] [--out bench/results_viewer.json]

Three loops, each for ``--seconds``, each counting :meth:`dostwins.viewer.scene3d.SceneView.update` calls:

- ``update``: the update alone (body poses, frustum poses and both camera images JPEG-encoded and queued), with
  images rendered once beforehand: the viewer's own cost per frame;
- ``playback``: what the timeline does per step of a recorded episode: the twin put at the step's recorded state
  (``set_sim_state``), both views rendered by the twin's renderer, the update;
- ``playback_images_capped``: the same as the timeline plays it: poses every step, the camera images rendered
  at most every ``IMAGE_PERIOD_S`` (0.1 s) (:meth:`dostwins.viewer.playback.PlaybackPanel.show`);
- ``live``: a control step of the twin (physics, both views rendered, the observation) and the update (live mode
  and teleoperation per step, without the policy).

The goal is >= 20 updates/s. Chromium is Debian's (``chromium``) with SwiftShader
(software WebGL); it draws on the same CPU cores, as it would on a laptop without a GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import dostwins  # noqa: E402,F401  (MUJOCO_GL before mujoco)


def rate(fn, seconds: float) -> dict:  # noqa: ANN001
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn(n)
        n += 1
    dt = time.perf_counter() - t0
    return {"updates": n, "seconds": round(dt, 3), "updates_per_s": round(n / dt, 2),
            "ms_per_update": round(1000 * dt / n, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="seconds per loop (default: 8)")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results_viewer.json",
                    help="JSON results (default: bench/results_viewer.json)")
    args = ap.parse_args()

    import contextlib
    import io

    import viser
    from playwright.sync_api import sync_playwright

    from dexvla.data.imagesize import ImageSize
    from dostwins.env import TwinEnv
    from dostwins.viewer.playback import IMAGE_PERIOD_S
    from dostwins.viewer.scene3d import SceneView
    from dostwins.viewer.widgets import twin_images

    size = ImageSize(height=224, width=224)
    env = TwinEnv("pick_cube", robot="panda", views=("front", "wrist"), image_size=size)
    obs = env.reset(0)
    expert = env.expert()
    states = []
    for _ in range(60):  # a recorded episode to play back: the expert's states
        states.append(env.sim_state())
        obs, *_ = env.step(expert.act(env))
    env.reset(0)
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    scene = SceneView(server, env)
    url = f"http://127.0.0.1:{server.get_port()}"
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=shutil.which("chromium"),
                                     args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"])
        page = browser.new_page(viewport={"width": 960, "height": 720})
        page.goto(url)
        t0 = time.perf_counter()
        while not server.get_clients():
            time.sleep(0.05)
        connect_s = time.perf_counter() - t0
        time.sleep(2.0)  # the meshes arrive and are drawn once
        images = twin_images(env)
        results = {"update": rate(lambda n: scene.update(images), args.seconds)}

        def play(n: int) -> None:
            env.set_sim_state(states[n % len(states)])
            scene.update(twin_images(env))
        results["playback"] = rate(play, args.seconds)
        last = [0.0]

        def play_capped(n: int) -> None:  # what the timeline does while playing (PlaybackPanel.show)
            env.set_sim_state(states[n % len(states)])
            now = time.monotonic()
            if now - last[0] < IMAGE_PERIOD_S:
                scene.update(None)
            else:
                last[0] = now
                scene.update(twin_images(env))
        results["playback_images_capped"] = rate(play_capped, args.seconds)
        results["playback_images_capped"]["image_period_s"] = IMAGE_PERIOD_S

        action = obs["state"]

        def live(n: int) -> None:
            o, *_ = env.step(action)
            scene.update(o["images"])
        results["live"] = rate(live, args.seconds)
        still = len(server.get_clients()) == 1
        browser.close()
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()
    env.close()
    out = {"bench": "viewer", "robot": "panda (7-DoF)", "views": {"front": size.to_wh(), "wrist": size.to_wh()},
           "browser": "Debian chromium, headless, SwiftShader WebGL, 960x720", "browser_connect_s": round(connect_s, 2),
           "client_still_connected": still, "results": results, "goal_updates_per_s": 20,
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                       "load_avg_1m": round(os.getloadavg()[0], 2)}}
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    for k, r in results.items():
        print(f"{k:9s} {r['updates_per_s']:7.1f} updates/s ({r['ms_per_update']:.1f} ms)")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
