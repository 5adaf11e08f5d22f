"""(placeholder: being written)"""

from __future__ import annotations

import argparse


def add_appearance(sub: argparse._SubParsersAction) -> None:
    pass
