"""Green screen: the twin's robot and objects drawn over a photo of the real cell (where no splat scan exists).

A world camera of a scene may name ``background``, a photo taken by that camera of the real cell without the robot
and the objects, at the camera's size (as calibrated)::

    [[cameras]]
    name = "front"
    calibration = "front.toml"
    background = "front_empty.png"     # beside the scene file (or under the repository), PNG/JPEG/...
    foreground = ["robot", "cube"]     # optional: what the twin draws over it (default: the robot and every object)

The twin renders the camera as usual (mesh, splat or hybrid) and keeps its pixels where the mesh renderer's
segmentation sees a geom of a foreground body; every other pixel shows the photo: the table, the floor, the
walls, and a scene object left out of ``foreground``. Occlusion follows the segmentation, so where the table or
a fixture left to the photo hides part of the robot, the photo shows there too. Leave a fixture to the photo only
where the photo shows it where the scene puts it (a fixture the scene moves per episode belongs in the
foreground). Cameras the robot carries take no background (theirs moves with the robot).

A twin rendered at another size than the camera's (``--size``) gets the photo resized to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import av
import numpy as np
from PIL import Image

from dexvla.data.imagesize import ImageSize
from dexvla.data.video import read_image

from ..robots.spec import ROBOT_PREFIX
from ..scene.spec import SceneError

if TYPE_CHECKING:
    from ..scene.build import Scene

ROBOT = "robot"  # the foreground name of every robot body


@dataclass
class Background:
    """One camera's photo (uint8 HxWx3 at the render size) and the geoms drawn over it."""

    image: np.ndarray
    geoms: np.ndarray  # int32 geom ids of the foreground bodies

    def mask(self, segmentation: np.ndarray) -> np.ndarray:
        """bool (H, W): where the twin's render is kept (a foreground geom is seen)."""
        return np.isin(segmentation, self.geoms)

    def composite(self, rgb: np.ndarray, segmentation: np.ndarray) -> np.ndarray:
        """The render where a foreground geom is seen, the photo elsewhere."""
        return np.where(self.mask(segmentation)[..., None], rgb, self.image)


def foreground_geoms(scene: Scene, names: list[str] | None = None) -> np.ndarray:
    """Geom ids of the bodies ``names`` names (``"robot"``: every robot body; else scene objects by name;
    default: the robot and every object)."""
    model = scene.model
    names = [ROBOT, *scene.objects] if names is None else names
    ids: list[np.ndarray] = []
    for name in names:
        if name == ROBOT:
            bodies = [b for b in range(model.nbody) if model.body(b).name.startswith(ROBOT_PREFIX)]
            ids.append(np.flatnonzero(np.isin(model.geom_bodyid, bodies)))
        elif name in scene.objects:
            ids.append(np.asarray(scene.objects[name].geoms))
        else:  # check_scene refuses these; a scene whose robot was replaced keeps "robot"
            raise SceneError(f"{scene.spec.source}: foreground name {name!r} is neither {ROBOT!r} nor an object")
    return np.unique(np.concatenate(ids)).astype(np.int32) if ids else np.zeros(0, np.int32)


def read_background(path: str | Path, size: ImageSize, render: ImageSize, where: str) -> np.ndarray:
    """The photo at ``path`` (which must be ``size``, the camera's), as uint8 HxWx3 at the ``render`` size."""
    try:
        img = read_image(Path(path))
    except FileNotFoundError:
        raise SceneError(f"{where}: no file {str(path)!r}") from None
    except (av.error.FFmpegError, OSError, ValueError) as e:
        raise SceneError(f"{where}: cannot read {path} as an image ({e})") from None
    got = ImageSize(height=img.shape[0], width=img.shape[1])
    if got != size:
        raise SceneError(f"{where}: {path} is {got} pixels, the camera's size is {size} (width x height)")
    if render != size:
        img = np.asarray(Image.fromarray(img).resize((render.width, render.height), Image.BILINEAR))
    return np.ascontiguousarray(img)


def scene_backgrounds(scene: Scene, sizes: dict[str, ImageSize]) -> dict[str, Background]:
    """The backgrounds of the cameras in ``sizes`` (model camera name -> render size) that name one."""
    out = {}
    for i, cam in enumerate(scene.spec.cameras):
        if cam.background is None or cam.name not in sizes:
            continue
        where = f"{scene.spec.source}: cameras[{i}].background"
        image = read_background(cam.background, cam.image_size, sizes[cam.name], where)
        out[cam.name] = Background(image, foreground_geoms(scene, cam.foreground))
    return out
