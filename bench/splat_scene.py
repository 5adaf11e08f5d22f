"""The benchmark scene of the splat renderer: a twin scene in splat mode, exported for the GPU machine.

``python bench/splat_scene.py --out splat_scene.npz [--splats 100000] [--worlds 1024]`` builds the
pick_cube twin, makes its splats (every body's meshes, bound to the bodies), draws ``--worlds`` reset
layouts with the robot at random arm configurations, and writes the splats in body frames, the body
poses of every world and the front camera (OpenCV world-to-camera rotation, centre, intrinsics).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dostwins.render.raster import Views
from dostwins.render.splats import Splats

SCENE = "assets/scenes/pick_cube.toml"
CAMERA = "front"


def build(n_splats: int, worlds: int, size: tuple[int, int], seed: int = 0) -> dict[str, np.ndarray]:
    import mujoco

    from dostwins.render.twin import mesh_splats
    from dostwins.scene.build import Scene
    from dostwins.scene.cameras import intrinsics_matrix, opencv_rotation
    from dostwins.scene.spec import load_scene

    scene = Scene(load_scene(Path(__file__).resolve().parent.parent / SCENE))
    # pieces of at most 1.5 spacings: gaussians about a spacing wide, as a scan's are (not the renderer's surfels)
    made = mesh_splats(scene, list(range(scene.model.nbody)), spacing=0.003, max_splats=n_splats, edge=1.5)
    splats, body = made.lit(scene), made.body
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(scene.model)
    xpos, xquat = [], []
    home = scene.binding.home
    for _ in range(worlds):
        scene.reset(data, rng)
        scene.binding.set_home(data, home + rng.uniform(-0.3, 0.3, len(home)))
        mujoco.mj_forward(scene.model, data)
        xpos.append(data.xpos.copy())
        xquat.append(data.xquat.copy())
    scene.reset(data, np.random.default_rng(seed))
    cam = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
    K = intrinsics_matrix(scene.model, cam, *size)
    return {"means": splats.means, "quats": splats.quats, "scales": splats.scales, "opacities": splats.opacities,
            "sh": splats.sh, "body": body, "xpos": np.array(xpos, np.float32), "xquat": np.array(xquat, np.float32),
            "cam_rot": opencv_rotation(data, cam), "cam_pos": data.cam_xpos[cam].copy(), "K": K}


def load(path: str | Path) -> tuple[Splats, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(splats in body frames, body ids, xpos (W, B, 3), xquat (W, B, 4), camera rotation, camera centre, K)."""
    z = np.load(path)
    s = Splats(z["means"], z["quats"], z["scales"], z["opacities"], z["sh"])
    return s, z["body"], z["xpos"], z["xquat"], z["cam_rot"], z["cam_pos"], z["K"]


def views(cam_rot: np.ndarray, cam_pos: np.ndarray, K: np.ndarray, worlds: int, width: int, height: int,
          size: tuple[int, int]) -> Views:
    """One view per world of the exported camera, its intrinsics rescaled from ``size`` to width x height."""
    sx, sy = width / size[0], height / size[1]
    intr = np.array([K[0, 0] * sx, K[1, 1] * sy, K[0, 2] * sx, K[1, 2] * sy])
    return Views(np.repeat(cam_rot[None], worlds, 0), np.repeat(cam_pos[None], worlds, 0),
                 np.repeat(intr[None], worlds, 0), np.arange(worlds, dtype=np.int32))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--splats", type=int, default=100_000)
    p.add_argument("--worlds", type=int, default=1024)
    a = p.parse_args()
    z = build(a.splats, a.worlds, (224, 224))
    np.savez_compressed(a.out, **z)
    print(f"{a.out}: {len(z['means'])} splats on {len(np.unique(z['body']))} bodies, {a.worlds} worlds, "
          f"{a.out.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
