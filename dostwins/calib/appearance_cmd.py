"""``dostwins calibrate appearance``: an appearance calibration file (colour per camera, light scales) from recorded
episodes and the twin at the same states."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..assets import REPO_ASSETS

from ..scene.appearance import COLOUR_MODELS
from ..scene.paths import scene_path_text
from ..scene.spec import RENDER_MODES
from .appearance import AppearanceFit, AppearanceOptions
from .outputs import check_output


def add_appearance(sub: argparse._SubParsersAction) -> None:
    from ..cli import PROGRESS_HELP

    d = AppearanceOptions()
    q = sub.add_parser("appearance", help="a colour transform per camera and the light intensities that make the "
                                          "twin's frames look like recorded ones",
                       description="Put the twin at recorded states (as `dostwins replay --mode states` does: the "
                                   "'sim' key of a twin recording, else the recorded joint states), render every "
                                   "recorded camera and fit, per camera, the colour transform that maps the twin's "
                                   "frames onto the recorded ones (affine: 3x3 + bias; gamma: per channel gain * "
                                   "x^gamma + bias), and with --lights the scene's light intensities too (a bounded "
                                   "search that re-renders the frames). Writes OUT, an appearance file the scene "
                                   "names (appearance = \"...\"), and prints PSNR before and after per camera, on "
                                   "the fitted frames and on held-out ones.",
                       epilog=f"Held out: the last --holdout share of the episodes when there are two or more, else "
                              f"every k-th drawn frame of the one episode. A real robot's recording has no object "
                              f"poses: record the episodes with the objects at the scene's layout, or few of them "
                              f"in view. Exit status 2 on bad input (a one-line error naming the file and field). "
                              f"{PROGRESS_HELP}")
    q.add_argument("episodes", nargs="+", type=Path, metavar="EPISODES",
                   help="Dexdata episodes: an episode's .jsonl, or a dataset folder (every episode)")
    q.add_argument("--scene", required=True, help="the cell's scene: a name under assets/scenes/ or a .toml path")
    q.add_argument("--out", type=Path, required=True,
                   help="appearance file to write, e.g. calibration/<cell>/appearance.toml")
    q.add_argument("--model", choices=COLOUR_MODELS, default=d.model,
                   help=f"colour transform per camera: affine (3x3 matrix + bias) or gamma (per channel) "
                        f"(default: {d.model})")
    q.add_argument("--lights", action="store_true",
                   help="also fit the light intensities (headlight ambient and diffuse, each light's diffuse) "
                        "(default: off: the scene's lights, and the colour transform alone)")
    q.add_argument("--light-evals", type=int, default=d.light_evals,
                   help=f"with --lights: the most renders of the fitted frames the search makes "
                        f"(default: {d.light_evals})")
    q.add_argument("--frames", type=int, default=d.frames,
                   help=f"frames drawn from each episode, evenly spread (default: {d.frames})")
    q.add_argument("--max-frames", type=int, default=d.max_frames,
                   help=f"the most frames drawn in all (fewer per episode when there are many; default: "
                        f"{d.max_frames})")
    q.add_argument("--holdout", type=float, default=d.holdout,
                   help=f"share of the frames held out of the fit, to measure it on (default: {d.holdout:g})")
    q.add_argument("--views", nargs="+", metavar="VIEW",
                   help="cameras to calibrate, as the episodes name them (default: every recorded camera)")
    q.add_argument("--render-mode", choices=RENDER_MODES,
                   help="render every camera as meshes, gaussian splats or both (default: as recorded, else each "
                        "camera's own mode)")
    q.set_defaults(func=_appearance)


def _appearance(args: argparse.Namespace) -> int:
    from ..cli import _scene_path
    from .appearance import fit_appearance
    from .twin_frames import TwinAtStates, open_episodes

    opts = AppearanceOptions(model=args.model, lights=args.lights, light_evals=args.light_evals, frames=args.frames,
                             max_frames=args.max_frames, holdout=args.holdout)
    scene = _scene_path(args.scene)
    if args.out.suffix != ".toml":
        raise ValueError(f"--out {args.out}: an appearance file is a .toml")
    check_output(args.out, "--out")
    episodes = open_episodes(args.episodes)
    twin = TwinAtStates(episodes, scene, args.render_mode)
    try:
        views = twin.views()
        for v in args.views or []:
            if v not in views:
                raise ValueError(f"--views: {v!r} is not a recorded camera ({', '.join(views)})")
        samples = twin.draw(args.views or views, opts.frames, opts.max_frames, opts.holdout)
        fit = fit_appearance(twin, samples, opts.model, opts.lights, opts.light_evals, progress=True)
    finally:
        twin.close()
    fit.appearance.write(args.out)
    print(report(fit, args.out, scene))
    return 0


def _db(v: float | None) -> str:
    return "-" if v is None else ("inf" if math.isinf(v) else f"{v:.2f}")


def report(fit: AppearanceFit, out: Path, scene: Path) -> str:
    """The terminal summary: per camera PSNR before -> after (fitted and held-out frames), the lights."""
    a = fit.appearance
    lines = [f"{out}: {a.fit['model']} colour per camera"
             + (f", light scales ({fit.evaluations} renders)" if a.fit["lights_fitted"] else "")
             + f", from {a.fit['frames']} frames of {a.fit['episodes']} episode(s) in {fit.seconds:.1f} s"]
    width = max(len("camera"), *(len(v) for v in fit.cameras))
    lines.append(f"  {'camera':<{width}}  PSNR dB before -> after   held-out before -> after")
    for v, c in fit.cameras.items():
        held = f"{_db(c.psnr_before_heldout)} -> {_db(c.psnr_after_heldout)}" if c.heldout_frames else "-"
        lines.append(f"  {v:<{width}}  {_db(c.psnr_before):>6} -> {_db(c.psnr_after):<6}          {held}")
    if a.fit["lights_fitted"]:
        lt = a.lights
        each = ", ".join(f"{k} x{s:.3f}" for k, s in lt.diffuse.items())
        lines.append(f"  lights: headlight ambient x{lt.headlight_ambient:.3f}, diffuse x{lt.headlight_diffuse:.3f}"
                     + (f"; {each}" if each else ""))
    where = scene
    if scene.absolute().is_relative_to(REPO_ASSETS.absolute()):  # a shipped scene: the lab's own copy, not it
        where = f"your cell's scene file (a copy of {scene.name}, not the shipped {scene})"
    lines.append(f"name it in {where}: appearance = \"{scene_path_text(out, scene.parent)}\"")
    return "\n".join(lines)
