"""``dexvla data init``: write a dataset's ``meta.json`` from what its author knows, checked against its data.

A dataset written by another tool (videos and jsonl lines by the documented layout) has no ``meta.json``;
readers then assume 30 fps, absolute actions and no names. :func:`init_meta` writes one from the author's
fps, cameras (``NAME`` or ``NAME:WxH``, in the order of their ``images_N`` keys), names, dims and action
meaning; where episodes exist already, every given fact is checked against the first episode (dims, the number
of views, each video's resolution), and what is not given is taken from it (sizes, dims).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

from .errors import DexdataError
from .imagesize import ImageSize
from .index import list_jsonl
from .meaning import DEFAULT_MEANING
from .meta import META_FILE, CameraSpec, DatasetMeta, write_meta
from .paths import JSONL_DIR

_CAMERA = re.compile(r"^(?P<name>[^:]+)(?::(?P<w>\d+)x(?P<h>\d+))?$")


def parse_camera(text: str) -> tuple[str, ImageSize | None]:
    """``NAME`` or ``NAME:WxH`` (width x height, as ``dexvla data info`` prints it) -> (name, size or None)."""
    m = _CAMERA.match(text)
    if not m:
        raise DexdataError("--camera", f"expected NAME or NAME:WxH (e.g. front:640x480, width x height), got {text!r}")
    size = None
    if m.group("w"):
        try:
            size = ImageSize.from_wh([int(m.group("w")), int(m.group("h"))])
        except ValueError as e:
            raise DexdataError("--camera", f"{text!r}: {e}") from None
    return m.group("name"), size


def init_meta(root: str | Path, fps: float, cameras: Sequence[tuple[str, ImageSize | None]] = (),
              state_names: Sequence[str] | None = None, action_names: Sequence[str] | None = None,
              state_dim: int | None = None, action_dim: int | None = None, action_meaning: str = DEFAULT_MEANING,
              robot: str | None = None, non_delta_dims: Sequence[int] = (), periodic_dims: Sequence[int] = (),
              force: bool = False) -> DatasetMeta:
    """Write ``root/meta.json`` (atomically; an existing one only with ``force``) and return it."""
    root = Path(root)
    path = root / META_FILE
    if path.exists() and not force:
        raise DexdataError(path, "exists; pass --force to replace it")
    if root.exists() and not root.is_dir():
        raise DexdataError(root, "is not a folder")
    data = _from_data(root)
    cams = []
    if data is not None and len(cameras) != len(data.cameras):
        raise DexdataError(root / JSONL_DIR, f"the episodes hold {len(data.cameras)} views "
                                             f"({', '.join(c.key for c in data.cameras) or 'none'}), --camera "
                                             f"names {len(cameras)}: name one camera per images_N key, in order")
    for i, (name, size) in enumerate(cameras):
        found = data.cameras[i] if data is not None else None
        if found is not None and size is not None and (found.height, found.width) != (size.height, size.width):
            raise DexdataError("--camera", f"{name}: its videos ({found.key}) are {found.size}, not {size} "
                                           f"(NAME:WxH is width x height)")
        if size is None and found is None:
            raise DexdataError("--camera", f"{name}: give its size as {name}:WxH (there are no episodes to read "
                                           f"it from)")
        size = size or found.size
        cams.append(CameraSpec(name, height=size.height, width=size.width, key=found.key if found else "",
                               depth=found.depth if found else False))
    dims = {"state_dim": state_dim, "action_dim": action_dim}
    names = {"state_dim": state_names, "action_dim": action_names}
    for field, given in dims.items():
        stored = getattr(data, field) if data is not None else None
        named = len(names[field]) if names[field] is not None else None
        for label, value in (("--" + field.replace("_", "-"), given), (f"--{field[:-4]}-names", named)):
            if value is not None and stored is not None and value != stored:
                raise DexdataError(label, f"{value} values, but the episodes' {field[:-4]}s have {stored}")
        dims[field] = given if given is not None else named if named is not None else stored
    meta = DatasetMeta(fps=fps, cameras=cams, state_names=list(state_names) if state_names is not None else None,
                       action_names=list(action_names) if action_names is not None else None,
                       action_meaning=action_meaning, robot=robot, non_delta_dims=list(non_delta_dims),
                       periodic_dims=list(periodic_dims), **dims)
    root.mkdir(parents=True, exist_ok=True)
    write_meta(root, meta)
    return meta


def _from_data(root: Path) -> DatasetMeta | None:
    """What the first episode shows (views, their sizes, dims), or None where there is no episode yet."""
    from .reader import infer_meta  # PyAV: only to read existing videos

    if not (root / JSONL_DIR).is_dir() or not list_jsonl(root):
        return None
    return infer_meta(root)
