"""The size of an image in memory: one type for dexvla and dostwins, its fields read by name.

    size = ImageSize(height=480, width=640)
    size.width, size.height        # never size[0] or an unpacking: no call site depends on an order
    ImageSize.from_wh([640, 480])  # from the [width, height] pairs of the formats that store that order
    str(size)                      # "640x480"

Files keep the order they have always had; each is converted where it is read or written:

- Dexdata ``meta.json`` cameras: named ``height`` and ``width`` fields (:attr:`dexvla.data.meta.CameraSpec.size`);
- ``GET /v1/info`` (``PolicyInfo.camera_sizes``, ``image_size``) and an Exp's ``dataset.camera_sizes``:
  ``[height, width]``;
- dostwins scene TOML and camera calibration files (``size``), ``meta.json``'s ``collect.image_size`` and
  an evaluation's ``eval.json`` ``twin.size``: ``[width, height]``;
- command lines (``--size``): ``W H`` everywhere (``--size 640 480`` is 640x480).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence


class ImageSize(NamedTuple):
    """Pixels: ``height`` rows of ``width`` columns (an image array is ``[height, width, ...]``)."""

    height: int
    width: int

    @classmethod
    def from_wh(cls, wh: Sequence[int]) -> ImageSize:
        """From a ``[width, height]`` pair (scene files, ``--size W H``); a ValueError unless both are >= 1."""
        width, height = (int(v) for v in wh)
        if width < 1 or height < 1:
            raise ValueError(f"expected a width and height of at least 1 pixel, got {width} {height}")
        return cls(height=height, width=width)

    def to_wh(self) -> list[int]:
        """As the ``[width, height]`` pair the files of that order hold."""
        return [self.width, self.height]

    def __str__(self) -> str:
        return f"{self.width}x{self.height}"


def image_size(value: Any, what: str = "image_size") -> ImageSize | None:
    """``value`` if it is an :class:`ImageSize` (or None); a plain pair is refused, naming ``what``: callers
    of one side read it as (width, height), of the other as (height, width), so its order is a guess."""
    if value is None or isinstance(value, ImageSize):
        return value
    raise TypeError(f"{what}: expected ImageSize(height=..., width=...), got {value!r} (a plain pair's order is "
                    f"ambiguous)")
