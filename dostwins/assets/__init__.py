"""Assets: files inside installed asset packages (robot models), located without importing them; the
project's own ``assets/`` folder (``REPO_ASSETS``); TOML files read with one-line errors."""

from __future__ import annotations

import importlib.metadata
import tomllib
from pathlib import Path
from typing import Any

REPO_ASSETS = Path(__file__).resolve().parents[2] / "assets"


class AssetError(Exception):
    """An asset package or file is missing (the message says what to install)."""


def package_file(dist: str, rel: str) -> Path:
    """``rel`` inside the installed distribution ``dist`` (e.g. 'genesis-world', 'genesis/assets/...')."""
    try:
        d = importlib.metadata.distribution(dist)
    except importlib.metadata.PackageNotFoundError:
        raise AssetError(f"asset package {dist!r} is not installed: run `make setup` (it installs the robot "
                         f"asset wheels with --no-deps)") from None
    path = Path(str(d.locate_file(rel)))
    if not path.exists():
        raise AssetError(f"{path}: missing from the installed {dist} {d.version}")
    return path


def repo_file(rel: str) -> Path:
    """A file the project ships under assets/."""
    path = REPO_ASSETS / rel
    if not path.exists():
        raise AssetError(f"{path}: missing")
    return path


def read_toml(path: Path, error: type[Exception], what: str) -> dict[str, Any]:
    """A TOML file's content; a missing, unreadable or malformed file raises ``error`` naming it."""
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{path}: cannot read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML: {e}") from None
