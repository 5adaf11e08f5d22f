"""Whole states of a sharded (FSDP2) run: gathered for a checkpoint, spread again on resume.

A checkpoint holds one format whatever the run that wrote it: full weights (``model.safetensors``), and an
optimizer state whose ``state`` and ``param_groups`` name parameters by their dotted names when an FSDP run
wrote it (``torch.optim.Optimizer.state_dict`` numbers them instead; :func:`load_optimizer_state` takes both).
So a run saved on N processes resumes on M, sharded or not: each rank reads the whole state and keeps its
shard (``torch.distributed.checkpoint.state_dict``, no ``.distcp`` files and nothing pickled).

Every function here whose docstring says *collective* must be called by every rank, in the same order.
``torch.distributed.checkpoint`` costs ~0.7 s to import; it is imported only when a model is sharded.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn


def is_sharded(module: nn.Module) -> bool:
    """Whether ``module``'s parameters are FSDP2 shards (DTensors)."""
    return any(hasattr(p, "full_tensor") for p in module.parameters())


def full_tensor(t: torch.Tensor) -> torch.Tensor:
    """``t`` whole: a DTensor's full value (*collective*), any other tensor as it is."""
    return t.full_tensor() if hasattr(t, "full_tensor") else t


def _options(**kw: bool) -> Any:  # noqa: ANN401 - StateDictOptions, imported here only
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    return StateDictOptions(**kw)


def gather_model_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The whole model's weights on rank 0's CPU, gathered from its shards (other ranks get ``{}``) (*collective*).
    Tied parameters (one parameter under several names, such as an LM head tied to the embeddings) come back as one
    tensor under each name, as ``model.state_dict()`` gives them, so the checkpoint stores them once."""
    from torch.distributed.checkpoint.state_dict import get_model_state_dict

    state = get_model_state_dict(model, options=_options(full_state_dict=True, cpu_offload=True))
    first: dict[int, str] = {}
    for name, p in model.named_parameters(remove_duplicate=False):
        owner = first.setdefault(id(p), name)
        if owner != name and owner in state and name in state:
            state[name] = state[owner]
    return state


def gather_optimizer_state(model: nn.Module, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """The whole optimizer state of a sharded ``model``, parameters named by their dotted names, on rank 0's CPU
    (other ranks get ``{}``) (*collective*)."""
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    return get_optimizer_state_dict(model, optimizer, options=_options(full_state_dict=True, cpu_offload=True))


def by_name(model: nn.Module, optimizer: torch.optim.Optimizer, state: Mapping[str, Any]) -> dict[str, Any]:
    """``state`` (``optimizer.state_dict()``'s numbered form, as a one-process run saves it) with the parameters
    named: the n-th parameter of the optimizer's groups, in order, is the n-th id of ``state``'s groups."""
    names = {id(p): n for n, p in model.named_parameters()}
    groups = state.get("param_groups", [])
    if len(groups) != len(optimizer.param_groups):
        raise ValueError(f"{len(groups)} parameter groups saved, the optimizer has {len(optimizer.param_groups)}")
    index: dict[Any, str] = {}
    for saved, live in zip(groups, optimizer.param_groups, strict=True):
        if len(saved["params"]) != len(live["params"]):
            raise ValueError(f"a group of {len(saved['params'])} parameters saved, the optimizer's has "
                             f"{len(live['params'])}")
        index.update((i, names[id(p)]) for i, p in zip(saved["params"], live["params"], strict=True))
    return {"state": {index[i]: v for i, v in state.get("state", {}).items()},
            "param_groups": [{**g, "params": [index[i] for i in g["params"]]} for g in groups]}


def names_parameters(state: Mapping[str, Any]) -> bool:
    """Whether an optimizer state names its parameters (an FSDP run's save) rather than numbering them."""
    return any(isinstance(p, str) for g in state.get("param_groups", []) for p in g.get("params", []))


def load_optimizer_state(model: nn.Module, optimizer: torch.optim.Optimizer, state: Mapping[str, Any]) -> None:
    """Give ``optimizer`` (built on ``model``'s parameters) a saved state of either form. An unsharded model with a
    numbered state loads it as torch does; otherwise the state is named (:func:`by_name`) and each rank keeps its
    shard of every tensor (*collective* when ``model`` is sharded)."""
    sharded = is_sharded(model)
    if not sharded and not names_parameters(state):
        optimizer.load_state_dict(state)
        return
    from torch.distributed.checkpoint.state_dict import set_optimizer_state_dict

    named = dict(state) if names_parameters(state) else by_name(model, optimizer, state)
    set_optimizer_state_dict(model, optimizer, named, options=_options(full_state_dict=True))
