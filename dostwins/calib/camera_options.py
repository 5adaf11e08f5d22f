"""The settings of camera calibration that the command line shows, without importing OpenCV (``dostwins --help``
stays fast): how many corners and pictures are needed, which distortion models can be fitted, what is rejected."""

from __future__ import annotations

MIN_CORNERS = 6  # corners a picture must show to be used
MIN_IMAGES = 4  # pictures with the board that a calibration needs
DISTORTION_TERMS = (0, 2, 4, 5, 8)  # how many of OpenCV's coefficients are fitted (k1 k2 | p1 p2 | k3 | k4 k5 k6)
DEFAULT_TERMS = 5
OUTLIER_PX = 1.0  # a picture whose RMS error exceeds this and 3x the median is left out and the fit redone
HAND_EYE_FAIL_PX = 5.0  # a hand-eye fit worse than this (RMS) is an error: wrong set-up or states
