"""(placeholder: being written)"""

from __future__ import annotations

import argparse


def add_board(sub: argparse._SubParsersAction) -> None:
    pass


def add_camera(sub: argparse._SubParsersAction) -> None:
    pass
