"""Appearance calibration: a colour transform per camera and the scene's light scales that make the twin's frames
match recorded ones photometrically (``dostwins calibrate appearance``; the file format: dostwins.scene.appearance).

The twin is put at recorded states (:mod:`dostwins.calib.twin_frames`) and its raw renders are compared with the
recorded frames pixel by pixel. For fixed lights the colour transform has a closed form per camera: ``affine`` is
linear least squares of the recorded colours on ``[r, g, b, 1]`` of the twin's, with a small pull of the matrix
toward the identity (:data:`RIDGE`: a cell seen in few colours leaves some directions of colour space open);
``gamma`` a bounded least-squares fit of ``gain * x ** gamma + bias`` per channel. Recorded pixels at 0 or 255 in
a channel are left out (a clipped value says only "at least"), and so are pixels near an edge of the render
(within :data:`FLAT_RADIUS`: chroma subsampling, compression and residual pose errors mix colours there); for a
camera with a background photo only the pixels the twin draws count.

Lights change the render itself, so they are searched (``lights=True``): Nelder-Mead over the logarithms of the
light scales (the headlight's ambient and diffuse, each light's diffuse), each evaluation re-rendering the
training frames and re-fitting the colour transforms in closed form; the cost is the mean squared error over the
cameras plus a small pull toward the lights the search started from (:data:`PRIOR`: an affine transform absorbs
a common brightness change of all lights, so only ratios between lights are well determined; the pull picks,
among lights that fit equally, the ones nearest the start). The search is bounded (``evals`` renders of the
training frames, scales within :data:`LIGHT_BOUNDS`) and deterministic.

PSNR is reported per camera before (the twin as the scene renders it now) and after (with the fitted appearance),
on the fitted frames and on held-out ones, over whole frames as the twin shows them (background photo included).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from dexvla.progress import Progress

from ..scene.appearance import COLOUR_MODELS, Appearance, ColourTransform, LightScales

if TYPE_CHECKING:  # the twin and its frames: only where a fit runs (the command's parser reads the options alone)
    from ..env import TwinEnv
    from .twin_frames import Sample, TwinAtStates, TwinFrame

LIGHT_BOUNDS = (0.2, 5.0)  # the light scales the search may reach
PRIOR = 1e-4  # weight of sum(log(scale / start) ** 2) in the search's cost (colours in [0, 1])
MAX_PIXELS = 200_000  # per camera in a fit (a seeded random subset beyond that)
RIDGE = 1e-4  # per pixel: the pull of the affine matrix toward the identity (where the colours seen leave it open)
FLAT_RADIUS = 1  # pixels: a fit uses pixels this far from any edge of the render ...
FLAT_TOLERANCE = 6  # ... (colour spread within the window, of 255)
MIN_FLAT = 0.05  # ... unless fewer than this share of the pixels are: then all
STEP = 0.3  # the search's first simplex: each log scale moved by this much (x1.35)


@dataclass(frozen=True)
class AppearanceOptions:
    """What ``dostwins calibrate appearance`` fits, and from how many frames (the one source of its defaults)."""

    model: str = "affine"  # affine | gamma (dostwins.scene.appearance.COLOUR_MODELS)
    lights: bool = False  # also search the light scales
    light_evals: int = 40  # the most renders of the fitted frames the light search makes
    frames: int = 12  # drawn per episode, evenly spread
    max_frames: int = 60  # drawn in all
    holdout: float = 0.25  # share held out of the fit

    def __post_init__(self) -> None:
        if self.model not in COLOUR_MODELS:
            raise ValueError(f"colour model must be one of {', '.join(COLOUR_MODELS)}, got {self.model!r}")
        for name in ("light_evals", "frames", "max_frames"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.holdout < 1:
            raise ValueError(f"holdout must be in [0, 1), got {self.holdout}")


@dataclass
class CameraFit:
    """What the fit measured for one view: PSNR (dB) before/after on fitted and held-out frames."""

    view: str
    transform: ColourTransform
    pixels: int
    frames: int
    heldout_frames: int
    psnr_before: float
    psnr_after: float
    psnr_before_heldout: float | None
    psnr_after_heldout: float | None

    def summary(self) -> dict[str, Any]:
        out = {"frames": self.frames, "pixels": self.pixels, "psnr_before": self.psnr_before,
               "psnr_after": self.psnr_after}
        if self.heldout_frames:
            out.update(heldout_frames=self.heldout_frames, psnr_before_heldout=self.psnr_before_heldout,
                       psnr_after_heldout=self.psnr_after_heldout)
        return out


@dataclass
class AppearanceFit:
    appearance: Appearance
    cameras: dict[str, CameraFit]
    lights_before: LightScales
    evaluations: int
    seconds: float
    costs: list[float] = field(default_factory=list)  # the search's cost at each evaluation


# ---------------------------------------------------------------------------------------------- colour fits
def fit_colour(model: str, twin: np.ndarray, real: np.ndarray) -> ColourTransform:
    """The transform of ``model`` taking ``twin`` colours (N, 3, in [0, 1]) to ``real`` ones, least squares."""
    if model not in COLOUR_MODELS:
        raise ValueError(f"colour model must be one of {', '.join(COLOUR_MODELS)}, got {model!r}")
    if len(twin) < 16:
        return ColourTransform(model=model)  # nothing to fit: identity
    A = np.concatenate([twin, np.ones((len(twin), 1))], axis=1)
    pull = RIDGE * len(twin) * np.diag([1.0, 1.0, 1.0, 0.0])  # toward the identity matrix (not the bias)
    W = np.linalg.solve(A.T @ A + pull, A.T @ real + pull @ np.vstack([np.eye(3), np.zeros((1, 3))]))
    affine = ColourTransform(model="affine", matrix=W[:3].T.copy(), bias=W[3].copy())
    if model == "affine":
        return affine
    from scipy.optimize import least_squares

    gamma, gain, bias = np.ones(3), np.ones(3), np.zeros(3)
    for c in range(3):
        x, y = twin[:, c], real[:, c]

        def residual(p: np.ndarray, x: np.ndarray = x, y: np.ndarray = y) -> np.ndarray:
            return p[0] * np.power(x, p[1]) + p[2] - y

        slope = float(np.clip(affine.matrix[c, c], 0.05, 10.0))
        start = np.array([slope, 1.0, float(np.clip(affine.bias[c], -0.9, 0.9))])
        r = least_squares(residual, start, bounds=([1e-3, 0.05, -1.0], [20.0, 20.0, 1.0]), method="trf")
        gain[c], gamma[c], bias[c] = r.x
    return ColourTransform(model="gamma", gamma=gamma, gain=gain, bias=bias)


def _usable(real: np.ndarray) -> np.ndarray:
    """Recorded pixels with no channel clipped at 0 or 255."""
    return np.all((real > 0) & (real < 255), axis=-1)


def _flat(raw: np.ndarray) -> np.ndarray:
    """Pixels of a render whose neighbourhood (``FLAT_RADIUS``) holds one colour (within ``FLAT_TOLERANCE``): away
    from edges, where chroma subsampling, compression and residual misalignment mix colours in recorded frames."""
    from scipy.ndimage import maximum_filter, minimum_filter

    size = (2 * FLAT_RADIUS + 1, 2 * FLAT_RADIUS + 1, 1)
    spread = maximum_filter(raw, size=size).astype(np.int16) - minimum_filter(raw, size=size)
    return np.all(spread <= FLAT_TOLERANCE, axis=-1)


def _pixels(frames: list[dict[str, TwinFrame]], samples: list[Sample], view: str) -> tuple[np.ndarray, np.ndarray]:
    """(twin, real) colours in [0, 1] of the pixels a fit of ``view`` uses over ``frames``."""
    xs, ys = [], []
    flat = [_flat(f[view].raw) for f in frames]
    use_flat = sum(int(m.sum()) for m in flat) >= MIN_FLAT * sum(m.size for m in flat)
    for f, s, fl in zip(frames, samples, flat, strict=True):
        real, tf = s.recorded[view], f[view]
        keep = _usable(real) & (fl if use_flat else True)
        keep = keep if tf.mask is None else keep & tf.mask
        xs.append(tf.raw[keep])
        ys.append(real[keep])
    x, y = np.concatenate(xs), np.concatenate(ys)
    if len(x) > MAX_PIXELS:
        pick = np.sort(np.random.default_rng(0).choice(len(x), MAX_PIXELS, replace=False))
        x, y = x[pick], y[pick]
    return x.astype(np.float64) / 255.0, y.astype(np.float64) / 255.0


def _shown(tf: TwinFrame, colour: ColourTransform | None, background: np.ndarray | None) -> np.ndarray:
    """The frame as the twin shows it (TwinRenderer.rgb): colour transform, then the background photo."""
    img = tf.raw if colour is None else colour.apply(tf.raw)
    return img if tf.mask is None else np.where(tf.mask[..., None], img, background)


def psnr(shown: list[np.ndarray], recorded: list[np.ndarray]) -> float:
    """PSNR (dB, peak 255) over all pixels of a set of frames (infinite when equal)."""
    se = sum(float(np.sum((a.astype(np.float64) - b) ** 2)) for a, b in zip(shown, recorded, strict=True))
    n = sum(a.size for a in shown)
    return math.inf if se == 0 else 10 * math.log10(255.0 ** 2 / (se / n))


# ---------------------------------------------------------------------------------------------- lights
def light_names(env: TwinEnv) -> list[str]:
    """The light scales a search fits: the headlight's ambient and diffuse, each light that has a diffuse."""
    m = env.model
    head = m.vis.headlight
    names = [n for n, v in (("headlight_ambient", head.ambient), ("headlight_diffuse", head.diffuse)) if np.any(v)]
    return names + [m.light(i).name for i in range(m.nlight) if np.any(m.light_diffuse[i])]


def _scales(start: LightScales, names: list[str], logs: np.ndarray) -> LightScales:
    out = replace(start, diffuse=dict(start.diffuse))
    for name, v in zip(names, logs, strict=True):
        scale = float(np.exp(v))
        if name in ("headlight_ambient", "headlight_diffuse"):
            setattr(out, name, scale)
        else:
            out.diffuse[name] = scale
    return out


def _logs(scales: LightScales, names: list[str]) -> np.ndarray:
    return np.log([max(1e-6, getattr(scales, n) if n.startswith("headlight_") else scales.diffuse.get(n, 1.0))
                   for n in names])


# ---------------------------------------------------------------------------------------------- the fit
def fit_appearance(twin: TwinAtStates, samples: list[Sample], model: str = "affine", lights: bool = False,
                   evals: int = 40, progress: bool = True) -> AppearanceFit:
    """Fit the views of ``samples`` (their recorded images' keys: view names): a ``model`` colour transform each
    and, with ``lights``, the light scales (at most ``evals`` re-renders of the training frames)."""
    if model not in COLOUR_MODELS:
        raise ValueError(f"colour model must be one of {', '.join(COLOUR_MODELS)}, got {model!r}")
    if evals < 1:
        raise ValueError(f"light evaluations must be >= 1, got {evals}")
    t0 = time.perf_counter()
    env = twin.env
    views = list(samples[0].recorded)
    cams = {v: env.views[v][0] for v in views}
    backgrounds = {v: (env.renderer.backgrounds[c].image if c in env.renderer.backgrounds else None)
                   for v, c in cams.items()}
    now = env.scene.appearance
    start = replace(now.lights, diffuse=dict(now.lights.diffuse)) if now is not None else LightScales()
    colours_now = {v: env.renderer.colours.get(c) for v, c in cams.items()}
    train_idx = [i for i, s in enumerate(samples) if not s.holdout]
    held_idx = [i for i, s in enumerate(samples) if s.holdout]
    train = [samples[i] for i in train_idx]

    def render(which: list[Sample], scales: LightScales, what: str) -> list[dict[str, TwinFrame]]:
        with Progress(f"calibrate appearance: {what}", len(which), unit="frames", enabled=progress) as bar:
            return twin.render(which, scales, bar)

    before = render(samples, start, f"the twin at {len(samples)} recorded states")
    evaluations, costs = 0, []
    best = start
    if lights:
        names = light_names(env)
        x0 = _logs(start, names)
        lo, hi = np.log(LIGHT_BOUNDS[0]), np.log(LIGHT_BOUNDS[1])
        seen: dict[bytes, float] = {}

        def cost(x: np.ndarray, frames: list[dict[str, TwinFrame]] | None = None) -> float:
            nonlocal evaluations
            x = np.clip(x, lo, hi)
            key = np.round(x, 6).tobytes()
            if key in seen:
                return seen[key]
            if frames is None:
                frames = twin.render(train, _scales(start, names, x))
                evaluations += 1
            total = 0.0
            for v in views:
                tw, real = _pixels(frames, train, v)
                fitted = fit_colour(model, tw, real)
                total += float(np.mean((fitted.apply_float(tw) - real) ** 2)) if len(tw) else 0.0
            c = total / len(views) + PRIOR * float(np.sum((x - x0) ** 2))
            seen[key] = c
            costs.append(c)
            for bar in bars:
                bar.update(1, f"cost {c:.3g}, best {min(costs):.3g}")
            return c

        from scipy.optimize import minimize

        bars: list[Progress] = []
        cost(x0, [before[i] for i in train_idx])  # the start, rendered already
        with Progress("calibrate appearance: light search", evals, unit="renders", enabled=progress) as bar:
            bars.append(bar)
            simplex = np.vstack([x0, x0 + STEP * np.eye(len(names))])
            minimize(cost, x0, method="Nelder-Mead", bounds=[(lo, hi)] * len(names),
                     options={"maxfev": evals, "initial_simplex": simplex, "xatol": 1e-3, "fatol": 1e-8})
        best = _scales(start, names, np.frombuffer(min(seen, key=seen.get), dtype=np.float64))
    after = before if best == start else render(samples, best, "the twin under the fitted lights")
    cameras, fitted = {}, {}
    for v in views:
        tw, real = _pixels([after[i] for i in train_idx], train, v)
        t = fitted[v] = fit_colour(model, tw, real)

        def score(frames: list[dict[str, TwinFrame]], idx: list[int], colour: ColourTransform | None,
                  v: str = v) -> float | None:
            if not idx:
                return None
            shown = [_shown(frames[i][v], colour, backgrounds[v]) for i in idx]
            return round(psnr(shown, [samples[i].recorded[v] for i in idx]), 3)

        cf = CameraFit(v, t, len(tw), len(train_idx), len(held_idx), score(before, train_idx, colours_now[v]),
                       score(after, train_idx, t), score(before, held_idx, colours_now[v]),
                       score(after, held_idx, t))
        t.fit = cf.summary()
        cameras[v] = cf
    seconds = time.perf_counter() - t0
    appearance = Appearance(cameras=fitted, lights=best,
                            fit={"model": model, "lights_fitted": lights, "episodes": len({s.episode for s in samples}),
                                 "frames": len(train_idx), "heldout_frames": len(held_idx),
                                 "light_evaluations": evaluations,
                                 "seconds": round(seconds, 2)})
    return AppearanceFit(appearance, cameras, start, evaluations, seconds, costs)
