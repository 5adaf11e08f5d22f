"""The one error type of the data layer: a message that names the file (and line) at fault."""

from __future__ import annotations


class DexdataError(Exception):
    """Bad or inconsistent Dexdata on disk, or a bad request to the data layer.

    The message is one line and starts with the file (and line, where one applies) at fault, e.g.
    ``jsonl/ep_000003.jsonl:17: state has 6 values, expected 7``.
    """

    def __init__(self, where: str, message: str, line: int | None = None):
        self.where = str(where)
        self.line = line
        self.message = message
        loc = f"{self.where}:{line}" if line is not None else self.where
        super().__init__(f"{loc}: {message}")
