"""The robot registry: ``register_robot`` at import of ``dostwins.robots.library``; ``get_robot`` by name."""

from __future__ import annotations

from .spec import RobotSpec

_ROBOTS: dict[str, RobotSpec] = {}
_SHIPPED: list[str] = []  # registered by dostwins.robots.library (imported robots are added by _load)


def register_robot(spec: RobotSpec) -> RobotSpec:
    if spec.name in _ROBOTS:
        raise ValueError(f"robot {spec.name!r} is registered twice")
    _ROBOTS[spec.name] = spec
    _SHIPPED.append(spec.name)
    return spec


def _load() -> None:
    from . import library  # noqa: F401  (registers the shipped robots)
    from .imported import imported_robots  # robots `dostwins robot import` wrote under assets/robots/

    for spec in imported_robots():
        if spec.name not in _ROBOTS:
            _ROBOTS[spec.name] = spec


def get_robot(name: str) -> RobotSpec:
    _load()
    try:
        return _ROBOTS[name]
    except KeyError:
        raise KeyError(f"no robot {name!r}; robots are {', '.join(sorted(_ROBOTS))}") from None


def robot_names() -> list[str]:
    _load()
    return sorted(_ROBOTS)


def shipped_robot_names() -> list[str]:
    """The robots the project ships (a name `dostwins robot import` may not take: the registry keeps these)."""
    from . import library  # noqa: F401  (registers them)

    return sorted(_SHIPPED)

