"""Camera calibration against known cameras: recovery errors and time for N rendered board pictures.

    .venv/bin/python bench/calibrate_camera.py                 # 20 pictures, 640x480, 3 seeds per set-up
    .venv/bin/python bench/calibrate_camera.py --pictures 10 --seeds 1

The "real" cell is the pick_cube scene with its front camera (and the Panda's wrist camera) drawn away from
nominal (dostwins.calib.board_scene.offset_camera: focal lengths +-5%, principal point +-2% of the image, pose
2 cm / 1.1 degrees std); the printed board (charuco:7x5, 40 mm squares) is rendered by MuJoCo, moved in front of
the fixed camera, carried by the gripper (eye-to-hand) or lying on the table under the wrist camera
(eye-in-hand). Calibration fits 5 distortion terms (the default), so it is not told that the twin's lens has
none. Time is detection + fit (+ hand-eye) on this machine's CPU, rendering apart.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import dostwins  # noqa: E402,F401  (MUJOCO_GL before MuJoCo loads)
import cv2  # noqa: E402

from dexvla.data.imagesize import ImageSize  # noqa: E402
from dostwins.assets import REPO_ASSETS  # noqa: E402
from dostwins.calib.board import DEFAULT_BOARD, parse_board  # noqa: E402
from dostwins.calib.board_scene import SETUPS, BoardScene, rendered_cell  # noqa: E402
from dostwins.calib.camera import calibrate_camera  # noqa: E402
from dostwins.calib.handeye import read_robot_states  # noqa: E402
from dostwins.calib.mounts import camera_mount  # noqa: E402
from dostwins.calib.transforms import from_pos_quat  # noqa: E402
from dostwins.robots.registry import get_robot  # noqa: E402
from dostwins.scene.spec import load_scene  # noqa: E402


def run(setup: str, seed: int, pictures: int, size: ImageSize, folder: Path) -> dict:
    scene = load_scene(REPO_ASSETS / "scenes" / "pick_cube.toml")
    t0 = time.perf_counter()
    cell = rendered_cell(setup, scene, folder, pictures, seed, size)
    render_s = time.perf_counter() - t0
    states = mount = None
    T_base = None
    if cell.states is not None:
        robot = get_robot(cell.nominal.robot.name)
        base = BoardScene(cell.nominal, parse_board(DEFAULT_BOARD))
        T_base = from_pos_quat(base.base_pos, base.base_quat)
        states = read_robot_states(cell.states, robot)
        mount = camera_mount(robot, cell.camera, T_base, "pick_cube")
    t0 = time.perf_counter()
    result = calibrate_camera(cell.pictures.paths, parse_board(DEFAULT_BOARD), states=states, mount=mount,
                              progress=False)
    calib_s = time.perf_counter() - t0
    errors = cell.errors(result.fields())
    return {"setup": setup, "seed": seed, "pictures": pictures, "used": len(result.used), "render_s": render_s,
            "calibrate_s": calib_s, "rms_px": result.intrinsics.rms_px,
            "hand_eye_rms_px": None if result.hand_eye is None else
            (sum(e * e for e in result.hand_eye.errors_px) / len(result.hand_eye.errors_px)) ** 0.5, **errors}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pictures", type=int, default=20, help="pictures per calibration (default: 20)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per set-up (default: 3)")
    p.add_argument("--size", type=int, nargs=2, default=[640, 480], metavar=("W", "H"),
                   help="picture width and height (default: 640 480)")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results_calibrate_camera.json",
                   help="JSON to write (default: bench/results_calibrate_camera.json)")
    args = p.parse_args()
    size = ImageSize.from_wh(args.size)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for setup in SETUPS:
            for seed in range(args.seeds):
                row = run(setup, seed, args.pictures, size, Path(tmp) / f"{setup}_{seed}")
                rows.append(row)
                pose = f", pose {row['pos_mm']:.2f} mm / {row['rot_deg']:.3f} deg" if "pos_mm" in row else ""
                print(f"{setup:12s} seed {seed}: intrinsics {row['intrinsics_rel'] * 100:.3f}%{pose}, "
                      f"{row['calibrate_s']:.2f} s ({row['render_s']:.1f} s rendering)", flush=True)
    summary = {}
    for setup in SETUPS:
        r = [x for x in rows if x["setup"] == setup]
        summary[setup] = {"intrinsics_rel_max": max(x["intrinsics_rel"] for x in r),
                          "calibrate_s_median": statistics.median(x["calibrate_s"] for x in r)}
        if "pos_mm" in r[0]:
            summary[setup].update(pos_mm_max=max(x["pos_mm"] for x in r), rot_deg_max=max(x["rot_deg"] for x in r))
    out = {"bench": "calibrate_camera", "pictures": args.pictures, "size": args.size, "board": DEFAULT_BOARD,
           "opencv": cv2.__version__, "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine(),
           "summary": summary, "runs": rows}
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    for setup, s in summary.items():
        print(f"{setup}: " + ", ".join(f"{k} {v:.4g}" for k, v in s.items()))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
