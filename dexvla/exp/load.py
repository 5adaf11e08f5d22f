"""An Exp back from a checkpoint: :func:`load_exp` rebuilds the Exp that trained it from what
:func:`~dexvla.policies.checkpoint.read_checkpoint` read (and checked) of the folder."""

from __future__ import annotations

from pathlib import Path

from ..checkpoint_files import CheckpointError
from ..policies.checkpoint import Checkpoint, read_checkpoint
from ..policies.recipe import exp_class, rebuild_exp
from . import policies  # noqa: F401  (registers every policy's Exp: the fallbacks below)
from .base import EXPS, BaseExp


def load_exp(source: str | Path | Checkpoint, import_modules: bool = True) -> tuple[BaseExp, Checkpoint]:
    """The Exp saved in a checkpoint folder (or its :class:`Checkpoint`), and the checkpoint.

    Its own class when it is loadable (:func:`~dexvla.policies.recipe.exp_class`: a class of the running script
    counts; with ``import_modules`` False, as for a checkpoint that is not trusted, nothing the checkpoint names is
    imported); else the registered Exp of its policy, which is exact when the class changed only config defaults
    or methods serving does not call. A class whose overrides of the inference methods (exp.json's
    ``exp_overrides``) would be lost that way is refused with a one-line error saying how to make it loadable; a
    checkpoint that predates the record is rebuilt with a warning. The model config is config.json's."""
    ck = source if isinstance(source, Checkpoint) else read_checkpoint(source)
    cls = exp_class(ck, import_modules)
    if cls is None or not issubclass(cls, BaseExp):
        if ck.policy not in EXPS:
            raise CheckpointError(f"{ck.config_path}: no Exp for policy {ck.policy!r} "
                                  f"(known: {', '.join(sorted(EXPS))})")
        cls = EXPS[ck.policy]
    return rebuild_exp(cls, ck), ck
