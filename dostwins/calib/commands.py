"""The calibration commands of ``dostwins``: ``excite`` and ``board`` (what a lab runs or prints before
recording) and ``calibrate controller|camera|appearance`` (what it runs on the recordings)."""

from __future__ import annotations

import argparse


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``excite``, ``board`` and ``calibrate`` to the ``dostwins`` parser's subcommands."""
    from .appearance_cmd import add_appearance
    from .camera_cmd import add_board, add_camera
    from .controller_cmd import add_controller, add_excite

    add_excite(sub)
    add_board(sub)
    q = sub.add_parser("calibrate", help="calibrate a twin from a real cell's recordings (controller, camera, "
                                         "appearance)",
                       description="Fit the twin to a real cell: `calibrate controller` identifies the drive from "
                                   "joint logs, `calibrate camera` the cameras from board pictures, `calibrate "
                                   "appearance` colour and light from recorded frames. Each writes a calibration "
                                   "file that a scene names.")
    csub = q.add_subparsers(dest="calibrate_cmd", metavar="WHAT", required=True)
    add_controller(csub)
    add_camera(csub)
    add_appearance(csub)
