"""Evaluation suites: named, fixed lists of episodes (task, robot, scene variant, seed).

A suite's episode list is known before anything runs, so an evaluation can be resumed and two submissions
scored on exactly the same episodes. Evaluation seeds start at 100000, away from the seeds ``dostwins
collect`` uses for demonstrations (0, 1, ...).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..external import PREFIX, is_external

EVAL_SEED = 100_000


@dataclass(frozen=True)
class Episode:
    task: str
    robot: str
    scene: str  # "" = the task's own scene; else a scene file under assets/scenes/ (a variant)
    seed: int

    @property
    def key(self) -> str:
        scene = Path(self.scene).stem if self.scene else "default"
        return f"{self.task}/{self.robot}/{scene}/{self.seed}"


@dataclass(frozen=True)
class SuiteEntry:
    task: str
    robot: str = ""  # "" = the task's first robot
    scene: str = ""
    episodes: int = 20


@dataclass(frozen=True)
class Suite:
    name: str
    description: str
    entries: tuple[SuiteEntry, ...] = field(default_factory=tuple)

    def episodes(self, n: int | None = None, seed: int | None = None) -> list[Episode]:
        """The suite's episodes: ``n`` per entry (default: the entry's count) from seed ``seed`` (default
        :data:`EVAL_SEED`), in a fixed order."""
        from ..tasks.base import get_task

        out = []
        for e in self.entries:
            robot = e.robot or get_task(e.task).robots[0]
            count = e.episodes if n is None else n
            first = EVAL_SEED if seed is None else seed
            out += [Episode(e.task, robot, e.scene, first + i) for i in range(count)]
        return out


SUITES: dict[str, Suite] = {}


def register_suite(suite: Suite) -> Suite:
    if suite.name in SUITES:
        raise ValueError(f"suite {suite.name!r} is already registered")
    SUITES[suite.name] = suite
    return suite


TASK_PREFIX = "task:"  # a suite of named tasks: task:<task>[/<robot>][,...]


def get_suite(name: str) -> Suite:
    """A registered suite; ``task:<task>[/<robot>][,<task>[/<robot>]...]`` (those tasks alone, each with the robot
    named or its first, on its own scene, 20 episodes each: e.g. ``task:stack_cube`` or ``task:pick_cube/ur5e``); or
    one of another project's benchmark: ``metaworld:mt10`` (MetaWorld's ten MT10 tasks), ``metaworld:<task>[,...]``
    (any of its 50, e.g. ``metaworld:reach-v3,pick-place-v3``), 20 episodes each."""
    if is_external(name):
        return _metaworld_suite(name)
    if name.startswith(TASK_PREFIX):
        return _task_suite(name)
    if name not in SUITES:
        raise KeyError(f"no suite {name!r}; suites: {', '.join(sorted(SUITES))}, task:<task>[/<robot>][,...], "
                       f"metaworld:mt10, metaworld:<task>[,<task>...]")
    return SUITES[name]


def _task_suite(name: str) -> Suite:
    from ..tasks.base import get_task

    entries = []
    for part in (p.strip() for p in name[len(TASK_PREFIX):].split(",")):
        if not part:
            continue
        task, _, robot = part.partition("/")
        robots = get_task(task).robots  # a KeyError naming the tasks
        if robot and robot not in robots:
            raise KeyError(f"suite {name!r}: task {task!r} runs on {', '.join(robots)}, not {robot!r}")
        entries.append(SuiteEntry(task, robot))
    if not entries:
        raise KeyError(f"suite {name!r} names no task (e.g. task:pick_cube or task:pick_cube/ur5e,stack_cube)")
    return Suite(name, f"the tasks {', '.join(e.task + (f' ({e.robot})' if e.robot else '') for e in entries)}",
                 tuple(entries))


def _metaworld_suite(name: str) -> Suite:
    from ..external.sideenv import MT10

    body = name[len(PREFIX):]
    tasks = MT10 if body == "mt10" else tuple(t.strip() for t in body.split(",") if t.strip())
    if not tasks:
        raise KeyError(f"suite {name!r} names no MetaWorld task (e.g. metaworld:reach-v3 or metaworld:mt10)")
    return Suite(name, f"MetaWorld {', '.join(tasks)} (in MetaWorld's own environment and process)",
                 tuple(SuiteEntry(PREFIX + t, "sawyer") for t in tasks))


register_suite(Suite("demo", "pick up the cube with the Panda, narrow layout (the README's end-to-end demo)",
                     (SuiteEntry("pick_cube", "panda", "pick_cube_demo.toml", episodes=20),)))
register_suite(Suite("pick_cube", "pick up the cube, every robot that can",
                     (SuiteEntry("pick_cube", "panda", episodes=50), SuiteEntry("pick_cube", "ur5e", episodes=50))))
register_suite(Suite("tabletop", "the single-arm tabletop tasks with the Panda",
                     tuple(SuiteEntry(t, "panda", episodes=20) for t in
                           ("pick_cube", "stack_cube", "fruits_in_basket", "set_plates", "push_buttons"))))
register_suite(Suite("bimanual", "ALOHA's handover", (SuiteEntry("aloha_handover", "aloha", episodes=20),)))
