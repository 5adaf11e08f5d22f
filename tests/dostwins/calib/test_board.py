"""The calibration board: one spec string, its errors, the printed PNG and its detection."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from PIL import Image

from dostwins.calib.board import (DEFAULT_BOARD, BoardError, BoardSpec, board_image, parse_board, printed_board)
from dostwins.calib.camera import detect_board
from dostwins.cli import main


def test_spec_round_trip_and_fields():
    spec = parse_board(DEFAULT_BOARD)
    assert spec == BoardSpec(7, 5, 0.04, 0.03, "4X4_50", False)
    assert parse_board(spec.text) == spec and spec.text == DEFAULT_BOARD
    legacy = parse_board("charuco:6X4, square=0.03 ,marker=0.022,dict=apriltag_36h11,legacy=true")
    assert (legacy.columns, legacy.rows, legacy.dictionary, legacy.legacy) == (6, 4, "APRILTAG_36H11", True)
    assert parse_board(legacy.text) == legacy
    assert spec.corners.shape == (24, 3) and np.allclose(spec.corners[0], [0.04, 0.04, 0])
    assert np.allclose(spec.corners[-1], [0.24, 0.16, 0])  # row by row, x along the columns


@pytest.mark.parametrize("text, names", [
    ("aruco:7x5,square=0.04,marker=0.03,dict=4X4_50", "must start with 'charuco:'"),
    ("charuco:7,square=0.04,marker=0.03,dict=4X4_50", "squares '7'"),
    ("charuco:1x5,square=0.04,marker=0.03,dict=4X4_50", "at least 2x2"),
    ("charuco:7x5,sqare=0.04,marker=0.03,dict=4X4_50", "unknown key 'sqare'"),
    ("charuco:7x5,square=0.04,marker=0.03", "missing dict"),
    ("charuco:7x5,square=4cm,marker=0.03,dict=4X4_50", "square='4cm': not a number"),
    ("charuco:7x5,square=40,marker=0.03,dict=4X4_50", "square='40': must be a length in metres"),
    ("charuco:7x5,square=0.04,marker=0.04,dict=4X4_50", "marker=0.04 must be smaller than square=0.04"),
    ("charuco:7x5,square=0.04,marker=0.03,dict=4X4_51", "dict='4X4_51': no such ArUco dictionary"),
    ("charuco:7x5,square=0.04,marker=0.03,dict=4X4_50,legacy=maybe", "legacy='maybe'"),
    ("charuco:7x5,square=0.04,marker=0.03,dict=4X4_50,square=0.05", "key 'square' given twice"),
    ("charuco:7x5,square=0.04,marker,dict=4X4_50", "'marker': expected key=value"),
    ("charuco:12x12,square=0.04,marker=0.03,dict=4X4_50", "has 50 markers, a 12x12 board needs 72"),
])
def test_bad_specs_name_the_key(text, names):
    with pytest.raises(BoardError) as e:
        parse_board(text)
    assert names in str(e.value) and "\n" not in str(e.value)


def test_the_image_shows_every_corner_where_the_board_frame_puts_it():
    spec = parse_board(DEFAULT_BOARD)
    image = board_image(spec, 40, 12)
    assert image.shape == (5 * 40 + 24, 7 * 40 + 24) and image.dtype == np.uint8
    ids, px = detect_board(image, spec)
    assert sorted(ids) == list(range(24))
    # corner (x, y) metres of the board frame is pixel margin + x / square * px, counted from the pixel corner (in
    # every OpenCV: releases with the half-pixel bias of opencv/opencv#25539 are corrected)
    want = 12 + spec.corners[ids, :2] / spec.square * 40 - 0.5
    np.testing.assert_allclose(px, want, atol=0.1)


def test_the_legacy_pattern_is_told_apart():
    new, old = (parse_board(f"charuco:5x4,square=0.03,marker=0.02,dict=5X5_50{x}") for x in ("", ",legacy=true"))
    image = board_image(old, 40, 20)
    assert len(detect_board(image, old)[0]) == 12
    assert len(detect_board(image, new)[0]) < 12  # read as the new pattern, the old board's corners do not match


def test_printed_at_its_size(tmp_path):
    spec = parse_board(DEFAULT_BOARD)
    b = printed_board(spec, dpi=300)
    assert abs(b.square_mm - 40) < 0.05 and b.fits == "A4"
    w, h = b.paper_mm
    assert abs(w - (280 + 10)) < 0.5 and abs(h - (200 + 10)) < 0.5  # squares rounded to whole pixels
    fit = printed_board(spec, size=(1000, 1000))
    assert fit.image.shape[1] <= 1000 and fit.image.shape[1] > 990  # as wide as the 1000 px allow
    with pytest.raises(BoardError, match="not both"):
        printed_board(spec, dpi=300, size=(100, 100))
    with pytest.raises(BoardError, match="too few to print"):
        printed_board(spec, size=(40, 40))


def test_board_command(tmp_path, capsys):
    out = tmp_path / "print" / "board.png"
    assert main(["board", "--out", str(out), "--dpi", "200"]) == 0
    text = capsys.readouterr().out
    assert "print at 100% scale" in text and "fits A4 landscape" in text and "a square 40.0" in text
    with Image.open(out) as im:
        assert abs(im.info["dpi"][0] - 200) < 0.01
        assert im.info["dostwins-board"] == DEFAULT_BOARD
        grey = np.array(im)
    ids, _ = detect_board(cv2.resize(grey, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA),
                          parse_board(DEFAULT_BOARD))
    assert len(ids) == 24
    assert main(["board", "--out", str(out), "--board", "charuco:7x5,square=0.04"]) == 2
    assert "missing marker, dict" in capsys.readouterr().err
    assert main(["board", "--out", str(tmp_path / "b.jpg")]) == 2
    assert "written as a .png" in capsys.readouterr().err
