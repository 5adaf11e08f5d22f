"""The calibration board: a ChArUco board named by one spec string, its OpenCV board and its printable image.

A spec names the board's squares (columns x rows), their side and the side of the ArUco markers in metres, and
the marker dictionary (any ``cv2.aruco.DICT_*`` name without the prefix)::

    charuco:7x5,square=0.04,marker=0.03,dict=4X4_50
    charuco:11x8,square=0.015,marker=0.011,dict=5X5_100,legacy=true

``legacy=true`` is the old pattern (OpenCV before 4.6 and some online generators, for boards with an even number of
rows): the first square of the top row is white there instead of black. The board frame is OpenCV's: the origin at
the outer top-left corner of the squares, x along the columns, y down the rows, z into the board (the printed face
looks along -z).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import cv2

DEFAULT_BOARD = "charuco:7x5,square=0.04,marker=0.03,dict=4X4_50"
BOARD_KEYS = ("square", "marker", "dict", "legacy")
INCH = 0.0254
MARGIN = 0.005  # metres of white around the squares on paper: inside A4 landscape for the default board
PAPERS = {"A4": (297.0, 210.0), "Letter": (279.4, 215.9), "A3": (420.0, 297.0)}  # landscape, mm


class BoardError(ValueError):
    """A board spec that cannot be used; the message names the spec and the key at fault."""


@dataclass(frozen=True)
class BoardSpec:
    columns: int  # squares along x
    rows: int  # squares along y
    square: float  # metres
    marker: float  # metres
    dictionary: str  # a cv2.aruco.DICT_* name without the prefix, e.g. "4X4_50"
    legacy: bool = False

    @property
    def text(self) -> str:
        """The spec string (parse(spec.text) == spec)."""
        legacy = ",legacy=true" if self.legacy else ""
        return (f"charuco:{self.columns}x{self.rows},square={self.square:g},marker={self.marker:g},"
                f"dict={self.dictionary}{legacy}")

    @property
    def extent(self) -> tuple[float, float]:
        """(width, height) of the squares in metres."""
        return self.columns * self.square, self.rows * self.square

    @property
    def corners(self) -> np.ndarray:
        """(N, 3) board-frame positions of the inner corners, in OpenCV's id order (row by row)."""
        return self.cv_board().getChessboardCorners().reshape(-1, 3).astype(np.float64)

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        import cv2

        board = cv2.aruco.CharucoBoard((self.columns, self.rows), self.square, self.marker,
                                       cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, f"DICT_{self.dictionary}")))
        board.setLegacyPattern(self.legacy)
        return board


def parse_board(text: str) -> BoardSpec:
    """The board a spec string names (see the module docstring); a bad spec raises BoardError naming the key."""
    import cv2

    if not isinstance(text, str) or not text.startswith("charuco:"):
        raise BoardError(f"board {text!r}: must start with 'charuco:' (e.g. {DEFAULT_BOARD})")
    parts = text[len("charuco:"):].split(",")
    dims = parts[0].lower().split("x")
    if len(dims) != 2 or not all(d.strip().isdigit() for d in dims):
        raise BoardError(f"board {text!r}: squares {parts[0]!r}: expected COLUMNSxROWS, e.g. 7x5")
    columns, rows = (int(d) for d in dims)
    if columns < 2 or rows < 2:
        raise BoardError(f"board {text!r}: squares {parts[0]!r}: at least 2x2 squares")
    values: dict[str, str] = {}
    for part in parts[1:]:
        key, sep, value = part.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not value:
            raise BoardError(f"board {text!r}: {part!r}: expected key=value (keys: {', '.join(BOARD_KEYS)})")
        if key not in BOARD_KEYS:
            raise BoardError(f"board {text!r}: unknown key {key!r} (keys: {', '.join(BOARD_KEYS)})")
        if key in values:
            raise BoardError(f"board {text!r}: key {key!r} given twice")
        values[key] = value
    missing = [k for k in ("square", "marker", "dict") if k not in values]
    if missing:
        raise BoardError(f"board {text!r}: missing {', '.join(missing)} (e.g. {DEFAULT_BOARD})")
    square, marker = (_length(text, k, values[k]) for k in ("square", "marker"))
    if marker >= square:
        raise BoardError(f"board {text!r}: marker={values['marker']} must be smaller than square={values['square']}")
    name = values["dict"].upper()
    if not hasattr(cv2.aruco, f"DICT_{name}"):
        known = sorted(n[5:] for n in dir(cv2.aruco) if n.startswith("DICT_") and n[5:].isupper())
        raise BoardError(f"board {text!r}: dict={values['dict']!r}: no such ArUco dictionary ({', '.join(known)})")
    legacy = values.get("legacy", "false").lower()
    if legacy not in ("true", "false", "1", "0"):
        raise BoardError(f"board {text!r}: legacy={values['legacy']!r}: expected true or false")
    spec = BoardSpec(columns, rows, square, marker, name, legacy in ("true", "1"))
    available = len(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, f"DICT_{name}")).bytesList)
    needed = columns * rows // 2
    if needed > available:
        raise BoardError(f"board {text!r}: dict={name} has {available} markers, a {columns}x{rows} board needs "
                         f"{needed}")
    return spec


def _length(text: str, key: str, value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise BoardError(f"board {text!r}: {key}={value!r}: not a number (metres)") from None
    if not (0 < v < 10):
        raise BoardError(f"board {text!r}: {key}={value!r}: must be a length in metres (0 < {key} < 10)")
    return v


def board_image(spec: BoardSpec, px_per_square: int, margin_px: int = 0) -> np.ndarray:
    """The board as a uint8 grey image (rows, columns): ``px_per_square`` pixels a square, a white margin of
    ``margin_px`` pixels around the squares (the squares' top-left corner is pixel (margin_px, margin_px))."""
    if px_per_square < 8:
        raise BoardError(f"board {spec.text!r}: {px_per_square} pixels a square is too few to print (at least 8)")
    w, h = spec.columns * px_per_square + 2 * margin_px, spec.rows * px_per_square + 2 * margin_px
    return spec.cv_board().generateImage((w, h), marginSize=margin_px, borderBits=1)


@dataclass(frozen=True)
class PrintedBoard:
    image: np.ndarray
    dpi: float
    px_per_square: int
    margin_px: int

    @property
    def paper_mm(self) -> tuple[float, float]:
        """(width, height) of the whole image printed at ``dpi``, millimetres."""
        h, w = self.image.shape[:2]
        return w / self.dpi * INCH * 1000, h / self.dpi * INCH * 1000

    @property
    def square_mm(self) -> float:
        """The side of a square printed at ``dpi`` (the spec's, up to the pixel rounding)."""
        return self.px_per_square / self.dpi * INCH * 1000

    @property
    def fits(self) -> str | None:
        """The smallest paper of PAPERS the image fits on at 100% (either way round), or None."""
        w, h = sorted(self.paper_mm, reverse=True)
        for name, (pw, ph) in sorted(PAPERS.items(), key=lambda p: p[1][0] * p[1][1]):
            if w <= pw and h <= ph:
                return name
        return None


def printed_board(spec: BoardSpec, dpi: float | None = None, size: tuple[int, int] | None = None,
                  margin: float | None = None) -> PrintedBoard:
    """The image to print: at ``dpi`` (a square then measures ``spec.square`` on paper, up to a pixel) or the
    largest that fits ``size`` (width, height in pixels; its dpi follows from the spec's square); ``margin`` metres
    of white around the squares (default MARGIN)."""
    if (dpi is None) == (size is None):
        raise BoardError("give a dpi or a size in pixels, not both")
    margin = MARGIN if margin is None else margin
    if margin < 0:
        raise BoardError(f"margin {margin}: must be >= 0 metres")
    m = margin / spec.square  # in squares
    if dpi is not None:
        if dpi <= 0:
            raise BoardError(f"dpi {dpi}: must be > 0")
        px = round(spec.square / INCH * dpi)
    else:
        assert size is not None
        w, h = size
        if w <= 0 or h <= 0:
            raise BoardError(f"size {w} {h}: must be > 0 pixels")
        px = int(min(w / (spec.columns + 2 * m), h / (spec.rows + 2 * m)))
        dpi = px / (spec.square / INCH)
    return PrintedBoard(board_image(spec, px, round(m * px)), float(dpi), px, round(m * px))


def write_board_png(board: PrintedBoard, spec: BoardSpec, path: Path) -> None:
    """The PNG a lab prints: its dpi in the file (so it prints at its size) and the spec in a text chunk."""
    from PIL import Image, PngImagePlugin

    info = PngImagePlugin.PngInfo()
    info.add_text("dostwins-board", spec.text)
    w, h = board.paper_mm
    info.add_text("dostwins-print", f"print at 100% scale: {w:.1f} x {h:.1f} mm, square {board.square_mm:.2f} mm")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(board.image).save(path, dpi=(board.dpi, board.dpi), pnginfo=info)
