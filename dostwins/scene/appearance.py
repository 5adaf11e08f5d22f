"""Appearance calibration files: the colour transform per camera and the light scales that make a twin's frames
look like a real cell's, as ``dostwins calibrate appearance`` writes them and a scene names them
(``appearance = "calibration/<cell>/appearance.toml"``, resolved like the scene's other calibration paths)::

    [lights]                      # scales of the compiled scene's light intensities (1 = as the scene says)
    headlight_ambient = 0.92      # the headlight's ambient intensity
    headlight_diffuse = 1.08      # the headlight's diffuse intensity
    [lights.diffuse]              # each light's diffuse intensity, by its name in the compiled scene: the scene's
    light0 = 1.15                 # [[lights]] are light0, light1, ...; lights of the robot model robot/<name>
    "robot/top" = 0.9

    [cameras.front]               # a camera by its view name (front, wrist) or its name in the model (robot/wrist)
    model = "affine"              # rgb = matrix @ rgb_twin + bias, colours in [0, 1]
    matrix = [[1.02, 0.03, -0.01], [0.0, 0.97, 0.02], [0.01, -0.02, 1.05]]
    bias = [0.012, -0.004, 0.02]
    [cameras.wrist]
    model = "gamma"               # per channel: rgb = gain * rgb_twin ** gamma + bias
    gamma = [1.1, 1.0, 0.92]
    gain = [1.0, 0.98, 1.03]
    bias = [0.0, 0.01, 0.0]

Every table and field is optional except a camera's ``model`` and its parameters. ``[fit]`` and
``[cameras.<name>.fit]`` tables (what the fit measured: PSNR before/after, frames) are kept for reading and
ignored when applying. The light scales are applied to the compiled model when the ``Scene`` is built (so a
scene's per-episode light jitter is relative to the calibrated intensities); the colour transforms by the
``TwinRenderer`` to every rendered frame of the camera, before a background photo is put in (the photo is the
real camera's already).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from dexvla.data.fsio import write_atomic

from ..assets import read_toml
from .spec import SceneError

COLOUR_MODELS = ("affine", "gamma")
_CAMERA_FIELDS = {"affine": ("matrix", "bias"), "gamma": ("gamma", "gain", "bias")}
_LIGHT_FIELDS = ("headlight_ambient", "headlight_diffuse", "diffuse")
_GAMMA_RANGE = (0.05, 20.0)


@dataclass
class ColourTransform:
    """``affine``: ``matrix @ rgb + bias``; ``gamma``: ``gain * rgb ** gamma + bias`` per channel (rgb in [0, 1])."""

    model: str = "affine"
    matrix: np.ndarray = field(default_factory=lambda: np.eye(3))
    bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gamma: np.ndarray = field(default_factory=lambda: np.ones(3))
    gain: np.ndarray = field(default_factory=lambda: np.ones(3))
    fit: dict[str, Any] = field(default_factory=dict)  # what the fit measured (written, not applied)

    def apply_float(self, rgb: np.ndarray) -> np.ndarray:
        """float (..., 3) in [0, 1] -> the transformed colours (not clipped)."""
        rgb = np.asarray(rgb, np.float64)
        if self.model == "affine":
            return rgb @ self.matrix.T + self.bias
        return self.gain * np.power(np.clip(rgb, 0.0, 1.0), self.gamma) + self.bias

    def apply(self, img: np.ndarray) -> np.ndarray:
        """uint8 (H, W, 3) -> uint8 (H, W, 3), rounded and clipped."""
        out = self.apply_float(img.astype(np.float32) / 255.0)
        return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)

    def to_toml(self, name: str) -> list[str]:
        lines = [f'[cameras."{name}"]', f'model = "{self.model}"']
        if self.model == "affine":
            lines.append("matrix = [" + ", ".join(_floats(r) for r in self.matrix) + "]")
        else:
            lines += [f"gamma = {_floats(self.gamma)}", f"gain = {_floats(self.gain)}"]
        lines.append(f"bias = {_floats(self.bias)}")
        if self.fit:
            lines += ["", f'[cameras."{name}".fit]', *_plain_table(self.fit)]
        return lines + [""]


@dataclass
class LightScales:
    """Scales of a compiled scene's light intensities: the headlight's ambient and diffuse, each light's diffuse
    (by its name in the model; lights not named keep theirs)."""

    headlight_ambient: float = 1.0
    headlight_diffuse: float = 1.0
    diffuse: dict[str, float] = field(default_factory=dict)

    def light_ids(self, model: mujoco.MjModel, where: str) -> dict[int, float]:
        out = {}
        for name, scale in self.diffuse.items():
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_LIGHT, name)
            if i < 0:
                names = [model.light(k).name for k in range(model.nlight)]
                raise SceneError(f"{where}: lights.diffuse.{name}: no light {name!r} in the scene (lights: "
                                 f"{', '.join(names) or 'none'})")
            out[i] = scale
        return out

    def apply(self, model: mujoco.MjModel, where: str, diffuse: np.ndarray | None = None,
              headlight: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Scale ``model``'s lights in place: from ``diffuse`` (L, 3) and ``headlight`` (ambient, diffuse) when
        given (the unscaled values, to apply again), else from what the model holds now."""
        base = model.light_diffuse.copy() if diffuse is None else np.asarray(diffuse)
        amb, dif = (model.vis.headlight.ambient.copy(), model.vis.headlight.diffuse.copy()) if headlight is None \
            else headlight
        model.light_diffuse[:] = base
        for i, scale in self.light_ids(model, where).items():
            model.light_diffuse[i] = base[i] * scale
        model.vis.headlight.ambient[:] = np.asarray(amb) * self.headlight_ambient
        model.vis.headlight.diffuse[:] = np.asarray(dif) * self.headlight_diffuse

    def to_toml(self) -> list[str]:
        lines = ["[lights]", f"headlight_ambient = {self.headlight_ambient!r}",
                 f"headlight_diffuse = {self.headlight_diffuse!r}"]
        if self.diffuse:
            lines += ["", "[lights.diffuse]", *(f'"{k}" = {float(v)!r}' for k, v in self.diffuse.items())]
        return lines + [""]


@dataclass
class Appearance:
    """An appearance calibration: ``cameras`` (name as in the file -> transform) and ``lights``."""

    cameras: dict[str, ColourTransform] = field(default_factory=dict)
    lights: LightScales = field(default_factory=LightScales)
    fit: dict[str, Any] = field(default_factory=dict)
    source: str = "<python>"

    @classmethod
    def load(cls, path: str | Path) -> Appearance:
        data = read_toml(Path(path), SceneError, "appearance calibration file")
        return appearance_from_dict(data, str(path))

    def to_toml(self) -> str:
        lines = ["# appearance calibration (dostwins calibrate appearance): a scene names it as appearance = \"...\"",
                 ""]
        if self.fit:
            lines += ["[fit]", *_plain_table(self.fit), ""]
        lines += self.lights.to_toml()
        for name, t in self.cameras.items():
            lines += t.to_toml(name)
        return "\n".join(lines)

    def write(self, path: str | Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        write_atomic(Path(path), self.to_toml())


def appearance_from_dict(data: dict[str, Any], where: str) -> Appearance:
    """A checked appearance calibration from its TOML structure (errors name ``where`` and the field)."""
    unknown = set(data) - {"lights", "cameras", "fit"}
    if unknown:
        raise SceneError(f"{where}: unknown fields {sorted(unknown)} (fields: lights, cameras, fit)")
    lights = LightScales()
    raw = _table(data.get("lights", {}), f"{where}: lights")
    for k, v in raw.items():
        at = f"{where}: lights.{k}"
        if k not in _LIGHT_FIELDS:
            raise SceneError(f"{at}: unknown field (fields: {', '.join(_LIGHT_FIELDS)})")
        if k == "diffuse":
            lights.diffuse = {name: _scale(s, f"{at}.{name}") for name, s in _table(v, at).items()}
        else:
            setattr(lights, k, _scale(v, at))
    cameras = {}
    for name, cam in _table(data.get("cameras", {}), f"{where}: cameras").items():
        cameras[name] = _camera(_table(cam, f"{where}: cameras.{name}"), f"{where}: cameras.{name}")
    return Appearance(cameras, lights, dict(_table(data.get("fit", {}), f"{where}: fit")), where)


def _camera(data: dict[str, Any], at: str) -> ColourTransform:
    model = data.get("model")
    if model not in COLOUR_MODELS:
        raise SceneError(f"{at}.model: expected one of {', '.join(COLOUR_MODELS)}, got {model!r}")
    allowed = ("model", *_CAMERA_FIELDS[model], "fit")
    for k in data:
        if k not in allowed:
            raise SceneError(f"{at}.{k}: unknown field for model {model!r} (fields: {', '.join(allowed)})")
    for k in _CAMERA_FIELDS[model]:
        if k not in data:
            raise SceneError(f"{at}.{k}: missing (model {model!r} needs {', '.join(_CAMERA_FIELDS[model])})")
    t = ColourTransform(model=model, bias=_vector(data["bias"], f"{at}.bias"),
                        fit=dict(_table(data.get("fit", {}), f"{at}.fit")))
    if model == "affine":
        m = data["matrix"]
        if not (isinstance(m, list) and len(m) == 3):
            raise SceneError(f"{at}.matrix: expected 3 rows of 3 numbers, got {m!r}")
        t.matrix = np.stack([_vector(r, f"{at}.matrix[{i}]") for i, r in enumerate(m)])
        if abs(np.linalg.det(t.matrix)) < 1e-6:
            raise SceneError(f"{at}.matrix: singular (it would map different colours to one)")
    else:
        t.gamma = _vector(data["gamma"], f"{at}.gamma")
        if not np.all((t.gamma >= _GAMMA_RANGE[0]) & (t.gamma <= _GAMMA_RANGE[1])):
            raise SceneError(f"{at}.gamma: expected 3 numbers in [{_GAMMA_RANGE[0]}, {_GAMMA_RANGE[1]}], "
                             f"got {data['gamma']!r}")
        t.gain = _vector(data["gain"], f"{at}.gain")
        if not np.all(t.gain > 0):
            raise SceneError(f"{at}.gain: expected 3 numbers > 0, got {data['gain']!r}")
    return t


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _scale(v: Any, at: str) -> float:
    if not (_number(v) and v >= 0):
        raise SceneError(f"{at}: expected a scale >= 0, got {v!r}")
    return float(v)


def _vector(v: Any, at: str) -> np.ndarray:
    if not (isinstance(v, list) and len(v) == 3 and all(map(_number, v))):
        raise SceneError(f"{at}: expected 3 numbers, got {v!r}")
    return np.asarray(v, np.float64)


def _table(v: Any, at: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise SceneError(f"{at}: expected a table, got {type(v).__name__}")
    return v


def _floats(v: Any) -> str:
    return "[" + ", ".join(repr(round(float(x), 6)) for x in v) + "]"


def _plain_table(d: dict[str, Any]) -> list[str]:
    """``key = value`` lines of numbers, strings, booleans and lists of them (what fit tables hold)."""
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        return repr(round(float(v), 6))
    return [f"{k} = {value(v)}" for k, v in d.items()]
