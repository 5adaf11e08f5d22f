"""The physics backends by name, and the check of a run's backend settings (no simulator imported: the CLI's
parsers and configs read this)."""

from __future__ import annotations

BACKENDS = ("mujoco", "mjwarp")
DEFAULT_BACKEND = "mujoco"


def check_backend(backend: str, worlds: int, owner: str) -> None:
    """A ValueError naming ``owner``'s field when ``backend`` is unknown or ``worlds`` < 1."""
    if backend not in BACKENDS:
        raise ValueError(f"{owner}.backend: no backend {backend!r}; backends are {', '.join(BACKENDS)}")
    if worlds < 1:
        raise ValueError(f"{owner}.worlds must be >= 1, got {worlds}")
