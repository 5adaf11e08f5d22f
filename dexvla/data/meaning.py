"""What a dataset's stored actions are (``meta.json``'s ``action_meaning``) and which action modes may train on them.

A dataset declares its actions as one of:

- ``absolute``: targets in the state's own space (end-effector poses or joint positions, one per frame; the
  default, and what ``action[t] = state[t+1]`` derives);
- ``delta``: per-step changes of the state (``dostwins collect --controller ee_delta``);
- ``relative``: offsets of each target from the frame's state;
- ``command``: commands in a space of their own (velocities, torques, a controller's set-points in other units):
  not comparable with the state, so never differenced against it.

An Exp's ``action.mode`` (and ``dexvla data stats --action-mode``) says how actions become model targets;
``auto`` (the default) takes the mode the meaning calls for: ``delta`` steps for absolute targets, the actions as
they are (``absolute``) for everything else. A mode that would difference actions which are not absolute targets
is refused, naming the file that declares the meaning.
"""

from __future__ import annotations

from pathlib import Path

from dexvla_client.types import ACTION_MEANINGS  # defined once, by the light client (served chunks carry them)

from ..config import ACTION_MODES, AUTO_MODE
from .errors import DexdataError

__all__ = ["ACTION_MEANINGS", "DEFAULT_MEANING", "DESCRIPTIONS", "auto_mode", "check_action_mode",
           "resolve_action_mode"]
DEFAULT_MEANING = "absolute"
DESCRIPTIONS = {
    "absolute": "targets in the state's space",
    "delta": "per-step changes of the state",
    "relative": "offsets from the frame's state",
    "command": "commands in their own space, not states",
}


def auto_mode(meaning: str) -> str:
    """The action mode ``auto`` stands for on actions of this meaning."""
    return "delta" if meaning == "absolute" else "absolute"


def check_action_mode(meaning: str, action_mode: str, where: str | Path) -> None:
    """Refuse a mode that transforms actions which are not absolute targets: ``delta`` and ``relative`` difference
    actions against their neighbours or the state, which would difference deltas twice and subtract a state from
    a command; only ``absolute`` keeps such actions as they are."""
    if meaning != "absolute" and action_mode != "absolute":
        raise DexdataError(where, f"action_meaning is {meaning!r} (the actions are {DESCRIPTIONS.get(meaning, meaning)}"
                                  f"): action mode {action_mode!r} would difference them against "
                                  f"{'the state' if action_mode == 'relative' else 'the state and each other'}; use "
                                  f"action mode auto or absolute (`dexvla data stats --action-mode auto`, an Exp: "
                                  f"--set action.mode=auto)")


def resolve_action_mode(mode: str, meaning: str, where: str | Path) -> str:
    """The concrete action mode for ``mode`` (``auto`` or one of ACTION_MODES) on actions of ``meaning``;
    DexdataError (naming ``where``) for a contradicting one."""
    if meaning not in ACTION_MEANINGS:
        raise DexdataError(where, f"action_meaning must be one of {', '.join(ACTION_MEANINGS)}, got {meaning!r}")
    if mode == AUTO_MODE:
        return auto_mode(meaning)
    if mode not in ACTION_MODES:
        raise DexdataError(where, f"action mode must be auto or one of {', '.join(ACTION_MODES)}, got {mode!r}")
    check_action_mode(meaning, mode, where)
    return mode
