"""Camera calibration from pictures of a ChArUco board: intrinsics and distortion (OpenCV), and with the robot's
state in each picture the camera's pose relative to the robot (dostwins.calib.handeye).

What comes out is a camera calibration file as scenes read it (dostwins.scene.cameras): ``size``, ``intrinsics``
``[fx, fy, cx, cy]`` in dostwins' convention (pixels counted from the top-left pixel's corner: OpenCV's principal
point + 0.5), ``distortion`` (OpenCV's k1, k2, p1, p2, k3), and with hand-eye ``pos`` and ``quat`` (MuJoCo's camera
axes: looking along -z, y up). The pose is in the world frame for a fixed camera when the scene is known (else in
the robot's base frame), in the mount body's frame for a camera the robot carries. Beside it, ``<name>.fit.json``
holds every picture's detection and reprojection error and the pictures where no board was found.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dexvla.data.fsio import write_atomic, write_json_atomic
from dexvla.data.imagesize import ImageSize
from dexvla.progress import Progress

from .board import BoardSpec
from .camera_options import (DEFAULT_TERMS, DISTORTION_TERMS, HAND_EYE_FAIL_PX, MIN_CORNERS, MIN_IMAGES,
                             OUTLIER_PX)
from .handeye import EYE_IN_HAND, EYE_TO_HAND, HandEye, RobotStates, solve_hand_eye
from .transforms import camera_frame_mujoco, from_rvec, to_pos_quat

_TERM_FLAGS = {0: cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
               2: cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST, 4: cv2.CALIB_FIX_K3, 5: 0,
               8: cv2.CALIB_RATIONAL_MODEL}


class ImageError(ValueError):
    """A picture that cannot be used at all (unreadable, another size); the message names the file."""


@dataclass
class Detection:
    """The board corners found in one picture (OpenCV pixel coordinates: the first pixel's centre is 0, 0)."""

    path: Path
    ids: np.ndarray  # (N,) corner ids
    image_points: np.ndarray  # (N, 2) float32
    object_points: np.ndarray  # (N, 3) float32, board frame
    error_px: float | None = None  # RMS reprojection error after the fit
    T_cam_board: np.ndarray | None = None  # the board's pose in the camera after the fit (OpenCV axes)


@dataclass
class Skipped:
    path: Path
    reason: str


def read_gray(path: Path) -> np.ndarray:
    """A picture as a uint8 grey image; one that cannot be read raises ImageError naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image")
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ImageError(f"{path}: cannot read it as an image (PNG, JPEG, TIFF, BMP, ...)")
    return image


def detect_board(image: np.ndarray, board: BoardSpec, detector: cv2.aruco.CharucoDetector | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(ids (N,), pixels (N, 2)) of the board's inner corners seen in ``image`` (N may be 0), in OpenCV's pixel
    convention (the first pixel's centre at 0, 0). OpenCV 4.x and 5.x shape these differently; both come out
    flat. OpenCV releases with the half-pixel bias of opencv/opencv#25539 are corrected (:func:`detector_bias`)."""
    detector = detector or cv2.aruco.CharucoDetector(board.cv_board())
    corners, ids, _, _ = detector.detectBoard(image)
    if ids is None or corners is None or len(ids) == 0:
        return np.zeros(0, dtype=np.int32), np.zeros((0, 2), dtype=np.float32)
    return ids.reshape(-1).astype(np.int32), (corners.reshape(-1, 2) - detector_bias()).astype(np.float32)


@functools.cache
def detector_bias() -> float:
    """What this OpenCV's ChArUco detector adds to every corner it finds, in pixels: 0.5 in releases before the fix
    of opencv/opencv#25539 (its sub-pixel refinement shifted corners by half a pixel), else 0. Measured once on a
    drawn board whose corners lie exactly on pixel boundaries."""
    from .board import DEFAULT_BOARD, board_image, parse_board

    spec = parse_board(DEFAULT_BOARD)
    px, margin = 40, 12
    image = board_image(spec, px, margin)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(spec.cv_board()).detectBoard(image)
    found = corners.reshape(-1, 2)
    want = margin + spec.corners[ids.reshape(-1), :2] / spec.square * px - 0.5
    bias = float(np.median(found - want))
    return 0.5 if abs(bias - 0.5) < 0.1 else 0.0


def detect_all(paths: list[Path], board: BoardSpec, progress: bool = True
               ) -> tuple[ImageSize, list[Detection], list[Skipped]]:
    """Read and detect every picture: (their size, the usable detections, the pictures without enough corners).
    A picture that cannot be read, or of another size than the first, is an error."""
    if not paths:
        raise ValueError("no pictures given")
    cv_board = board.cv_board()
    detector = cv2.aruco.CharucoDetector(cv_board)
    size: ImageSize | None = None
    first: Path | None = None
    found: list[Detection] = []
    skipped: list[Skipped] = []
    with Progress("detect board", len(paths), unit="images", enabled=progress) as bar:
        for path in paths:
            image = read_gray(path)
            here = ImageSize(height=image.shape[0], width=image.shape[1])
            if size is None:
                size, first = here, path
            elif here != size:
                raise ImageError(f"{path}: {here.width}x{here.height}, but {first} is {size.width}x{size.height} "
                                 f"(calibrate each camera and resolution on its own)")
            ids, pixels = detect_board(image, board, detector)
            if len(ids) < MIN_CORNERS:
                skipped.append(Skipped(path, "no board found" if len(ids) == 0 else
                                       f"only {len(ids)} corners (at least {MIN_CORNERS})"))
            else:
                obj, img = cv_board.matchImagePoints(pixels.reshape(-1, 1, 2), ids.reshape(-1, 1))
                found.append(Detection(path, ids, img.reshape(-1, 2).astype(np.float32),
                                       obj.reshape(-1, 3).astype(np.float32)))
            bar.update(1, f"{len(found)} with the board")
    assert size is not None
    return size, found, skipped


# ------------------------------------------------------------------------------------------------ intrinsics
@dataclass
class Intrinsics:
    size: ImageSize
    K: np.ndarray  # OpenCV's camera matrix
    dist: np.ndarray  # OpenCV's distortion coefficients (5, or 8 for the rational model)
    rms_px: float

    @property
    def values(self) -> list[float]:
        """[fx, fy, cx, cy] in dostwins' convention (principal point from the first pixel's corner)."""
        K = self.K
        return [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5]


def calibrate_intrinsics(size: ImageSize, detections: list[Detection], terms: int = DEFAULT_TERMS
                         ) -> tuple[Intrinsics, list[Detection], list[Skipped]]:
    """Intrinsics and distortion from the detections (each gets its error and board pose). A picture whose error is
    far above the others' (> OUTLIER_PX and 3x the median) is left out once and the fit redone: returns the fit,
    the detections used and those left out."""
    if terms not in DISTORTION_TERMS:
        raise ValueError(f"distortion terms {terms}: expected one of {', '.join(map(str, DISTORTION_TERMS))}")
    intr = _fit(size, detections, terms)
    errors = np.array([d.error_px for d in detections])
    bad = errors > max(OUTLIER_PX, 3 * float(np.median(errors)))
    outliers = []
    if bad.any() and (~bad).sum() >= MIN_IMAGES:
        outliers = [Skipped(d.path, f"reprojection error {d.error_px:.2f} px (the median is "
                                    f"{np.median(errors):.2f}): a bad detection or a moved board")
                    for d, b in zip(detections, bad, strict=True) if b]
        detections = [d for d, b in zip(detections, bad, strict=True) if not b]
        intr = _fit(size, detections, terms)
    return intr, detections, outliers


def _fit(size: ImageSize, detections: list[Detection], terms: int) -> Intrinsics:
    if len(detections) < MIN_IMAGES:
        raise ValueError(f"{len(detections)} pictures show the board: calibration needs at least {MIN_IMAGES}")
    flags = _TERM_FLAGS[terms]
    rms, K, dist, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(
        [d.object_points.reshape(-1, 1, 3) for d in detections], [d.image_points.reshape(-1, 1, 2) for d in detections],
        (size.width, size.height), None, None, flags=flags,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    for d, r, t, e in zip(detections, rvecs, tvecs, np.asarray(per_view).reshape(-1), strict=True):
        d.T_cam_board = from_rvec(r, t)
        d.error_px = float(e)
    return Intrinsics(size, K, np.asarray(dist, dtype=np.float64).reshape(-1), float(rms))


# ------------------------------------------------------------------------------------------------ the result
@dataclass
class CameraCalibration:
    """What ``dostwins calibrate camera`` found: intrinsics, and with hand-eye the camera's pose in ``frame``."""

    board: BoardSpec
    intrinsics: Intrinsics
    terms: int
    used: list[Detection]
    skipped: list[Skipped]  # no board, too few corners, or left out as an outlier
    hand_eye: HandEye | None = None
    pose: np.ndarray | None = None  # the camera in ``frame`` (MuJoCo's camera axes)
    frame: str | None = None  # what the pose is relative to, in words
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def distortion(self) -> list[float] | None:
        if self.terms == 0:
            return None
        return [float(v) for v in self.intrinsics.dist[:8 if self.terms == 8 else 5]]

    def fields(self) -> dict[str, Any]:
        """The calibration file's fields (dostwins.scene.cameras.CALIBRATION_FIELDS)."""
        size = self.intrinsics.size
        out: dict[str, Any] = {"size": [size.width, size.height], "intrinsics": self.intrinsics.values}
        if self.distortion is not None:
            out["distortion"] = self.distortion
        if self.pose is not None:
            pos, quat = to_pos_quat(self.pose)
            out["pos"], out["quat"] = [float(v) for v in pos], [float(v) for v in quat]
        return out

    def to_toml(self, fit_name: str) -> str:
        """The calibration file: its fields, with what they came from and every picture's error as comments."""
        lines = [f"# dostwins calibrate camera: board {self.board.text}",
                 f"# {len(self.used)} pictures used, {len(self.skipped)} not; reprojection RMS "
                 f"{self.intrinsics.rms_px:.3f} px; distortion terms fitted: {self.terms}"]
        if self.hand_eye is not None:
            he = self.hand_eye
            lines.append(f"# {he.mode}: pose in {self.frame}; hand-eye reprojection RMS "
                         f"{rms(he.errors_px):.3f} px")
        else:
            lines.append("# no robot states: intrinsics only (the scene keeps the camera's pose)")
        lines += [f"# {n}" for n in self.notes]
        lines.append(f"# every picture's error and the ones left out: {fit_name}")
        for i, d in enumerate(self.used):
            extra = "" if self.hand_eye is None else f", hand-eye {self.hand_eye.errors_px[i]:.3f} px"
            lines.append(f"#   {d.path.name}: {len(d.ids)} corners, {d.error_px:.3f} px{extra}")
        for s in self.skipped:
            lines.append(f"#   {s.path.name}: not used: {s.reason}")
        for key, value in self.fields().items():
            lines.append(f"{key} = [{', '.join(_num(v) for v in value)}]")
        return "\n".join(lines) + "\n"

    def report(self) -> dict[str, Any]:
        """Everything of the fit, for ``<name>.fit.json``."""
        intr = self.intrinsics
        out: dict[str, Any] = {
            "board": self.board.text, "size": [intr.size.width, intr.size.height], "fields": self.fields(),
            "opencv": {"camera_matrix": intr.K.tolist(), "dist_coeffs": intr.dist.tolist()},
            "distortion_terms": self.terms, "rms_px": intr.rms_px, "seconds": round(self.seconds, 3),
            "images": [{"file": str(d.path), "corners": int(len(d.ids)), "error_px": d.error_px} for d in self.used],
            "not_used": [{"file": str(s.path), "reason": s.reason} for s in self.skipped], "notes": self.notes}
        if self.hand_eye is not None:
            he = self.hand_eye
            out["hand_eye"] = {
                "mode": he.mode, "frame": self.frame, "rms_px": rms(he.errors_px),
                "rotation_span_deg": he.rotation_span_deg,
                "images": [{"file": str(d.path), "error_px": e, "pose_error_mm": pe[0], "pose_error_deg": pe[1]}
                           for d, e, pe in zip(self.used, he.errors_px, he.pose_errors, strict=True)],
                "board_pose": {"in": "tcp" if he.mode == EYE_TO_HAND else "robot base",
                               "pos": to_pos_quat(he.Y)[0].tolist(), "quat": to_pos_quat(he.Y)[1].tolist()}}
        return out

    def write(self, path: Path) -> Path:
        """Write the calibration file and ``<stem>.fit.json`` beside it; returns the latter's path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fit = path.with_name(path.stem + ".fit.json")
        write_atomic(path, self.to_toml(fit.name))
        write_json_atomic(fit, self.report())
        return fit


def rms(values: list[float]) -> float:
    """The root mean square of ``values`` (0 for none)."""
    return float(np.sqrt(np.mean(np.square(values)))) if values else 0.0


def _num(v: float) -> str:
    if isinstance(v, int):
        return str(v)
    return f"{v:.10g}" if math.isfinite(v) else "nan"


# ------------------------------------------------------------------------------------------------ the whole run
@dataclass(frozen=True)
class Mount:
    """Where the camera is, for hand-eye: ``mode``; ``T_frame_ref`` maps the solved pose (the robot base for
    eye-to-hand, the TCP for eye-in-hand) into the frame the file states (``frame`` in words)."""

    mode: str
    T_frame_ref: np.ndarray
    frame: str


def calibrate_camera(images: list[Path], board: BoardSpec, terms: int = DEFAULT_TERMS,
                     states: RobotStates | None = None, mount: Mount | None = None,
                     progress: bool = True) -> CameraCalibration:
    """Calibrate one camera from its pictures of ``board`` (and, with ``states`` and ``mount``, its pose)."""
    t0 = time.monotonic()
    images = [Path(p) for p in images]
    if states is not None:
        for p in images:
            states.pose_of(p)  # every picture has its row before anything is computed
    size, found, skipped = detect_all(images, board, progress)
    if len(found) < MIN_IMAGES:
        if not skipped:
            raise ValueError(f"the board ({board.text}) is found in all {len(images)} pictures given, at least "
                             f"{MIN_IMAGES} are needed: take more (15-30)")
        names = ", ".join(s.path.name for s in skipped[:5]) + (", ..." if len(skipped) > 5 else "")
        raise ValueError(f"the board ({board.text}) is found in {len(found)} of {len(images)} pictures, at least "
                         f"{MIN_IMAGES} are needed (not found: {names}); is it the board that was printed?")
    intr, used, outliers = calibrate_intrinsics(size, found, terms)
    result = CameraCalibration(board, intr, terms, used, skipped + outliers)
    if states is not None:
        if mount is None:
            raise ValueError("robot states need the camera's mount (eye-to-hand or eye-in-hand)")
        he = solve_hand_eye(mount.mode, [states.pose_of(d.path) for d in used], [d.T_cam_board for d in used],
                            [d.object_points for d in used], [d.image_points for d in used], intr.K, intr.dist)
        if rms(he.errors_px) > HAND_EYE_FAIL_PX:
            other = EYE_IN_HAND if mount.mode == EYE_TO_HAND else EYE_TO_HAND
            raise ValueError(f"the hand-eye fit ({mount.mode}) leaves {rms(he.errors_px):.1f} px RMS reprojection "
                             f"error (the board alone: {intr.rms_px:.2f} px): do the rows of {states.path} belong to "
                             f"these pictures, and is the camera not {other} (--camera)?")
        result.hand_eye = he
        result.pose = camera_frame_mujoco(mount.T_frame_ref @ he.camera_pose)
        result.frame = mount.frame
        if mount.mode == EYE_IN_HAND:
            result.notes.append("name this file in the scene's [robot.cameras.<view>] calibration")
    result.seconds = time.monotonic() - t0
    return result



