"""Benchmarks of other projects (MetaWorld), run in a virtual environment and process of their own, since their
simulators pin other MuJoCo versions than the twins': :mod:`.side` makes the environment, :mod:`.metaworld_worker`
runs there, :class:`.sideenv.SideEnv` stands in for a twin, so that ``dostwins eval --suite metaworld:mt10`` and
``dostwins collect --task metaworld:reach-v3`` run the evaluator and the Dexdata writer they run for twins."""

PREFIX = "metaworld:"  # a task or suite of MetaWorld (the one benchmark of another project so far)


def is_external(task: str) -> bool:
    """Whether ``task`` is another project's (``metaworld:<task>``) rather than a twin's."""
    return task.startswith(PREFIX)
