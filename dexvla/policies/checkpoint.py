"""What a checkpoint holds, written by :func:`checkpoint_json` and read back in one place, :func:`read_checkpoint`,
which checks the folder before anything of it is loaded. Torch-free: a mean-action baseline is served from it
without loading torch.

The two JSON files split the config, each part written once:

- ``config.json`` owns the model: ``{"policy": name, "model": the policy config's fields, "architecture": the
  towers' recorded architecture}`` (what rebuilds the network the weights beside it fit);
- ``exp.json`` owns the rest: ``{"exp": "module:qualname", "exp_overrides": [methods], "config": the Exp's other
  sections, "dataset": DatasetInfo}``, and ``"datasets": [DatasetInfo, ...]`` when it trained on several datasets
  (every one in training order, the first equal to ``dataset``; each dataset's stats in :func:`stats_file`'s file:
  ``norm_stats.json`` for the first, ``norm_stats.<name>.json`` for the others).

Checkpoints saved before this split hold the model section in ``exp.json`` too (``config.model``, and
``policy``); they read the same, ``config.json``'s copy wins.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..checkpoint_files import (CONFIG_FILE, EMA_FILE, EXP_FILE, NORM_STATS_FILE, TRAINER_STATE, CheckpointError,
                                MissingCheckpointFile, check_manifest, read_json_file, refuse_custom_code)
from ..data.errors import DexdataError
from ..data.stats import NormStats, stats_file
from ..config import DATASET_NAME
from ..fields import from_dict, to_dict
from .types import DatasetInfo, PolicyInfo

MODEL_SECTION = "model"  # the Exp's section that config.json holds


@dataclass
class Checkpoint:
    """A checkpoint folder's configs, dataset info and norm stats, as :func:`read_checkpoint` passed them.

    Args:
        folder: the checkpoint folder.
        exp: the Exp class that trained it, ``module:qualname`` ("" when not recorded).
        exp_overrides: the methods that class defines beyond its policy's registered Exp (None: not recorded).
        sections: the Exp's config sections but the model (trainer, optimizer, data, action, tokenizer, inference).
        policy: the registered policy name (config.json).
        model: the policy config's fields (config.json).
        architecture: the towers' recorded architecture (None: built from model.vlm's names).
        dataset: what the policy knows of its training data (the dataset it serves: the first one, or the one
            :meth:`serving` picked).
        stats: the normalization statistics of that dataset (norm_stats.json, or its norm_stats.<name>.json).
        datasets: every dataset it trained on, in order, each with its statistics ([]: ``dataset`` alone).
    """

    folder: Path
    exp: str
    exp_overrides: list[str] | None
    sections: dict[str, Any]
    policy: str
    model: dict[str, Any]
    architecture: dict[str, Any] | None
    dataset: DatasetInfo
    stats: NormStats
    datasets: list[tuple[DatasetInfo, NormStats]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.datasets:
            self.datasets = [(self.dataset, self.stats)]

    def serving(self, dataset: str = "") -> Checkpoint:
        """The checkpoint as it serves ``dataset``: the one of that name, else the first of that robot ("": the
        first dataset; a server of one robot's dataset also takes its other datasets' stats for their prompts:
        :class:`~dexvla.policies.runtime.Policy`). ``dataset`` and ``stats`` become that dataset's; CheckpointError
        naming the datasets when none is."""
        if not dataset:
            return replace(self, dataset=self.datasets[0][0], stats=self.datasets[0][1])
        named = [d for d in self.datasets if d[0].name == dataset] or \
            [d for d in self.datasets if d[0].robot == dataset]
        if not named:
            known = ", ".join(f"{d.name or '(unnamed)'} ({d.robot or 'no robot'})" for d, _ in self.datasets)
            raise CheckpointError(f"{self.exp_path}: no dataset or robot {dataset!r} (it trained on {known})")
        return replace(self, dataset=named[0][0], stats=named[0][1])

    @property
    def exp_path(self) -> Path:
        return self.folder / EXP_FILE

    @property
    def config_path(self) -> Path:
        return self.folder / CONFIG_FILE

    def exp_config(self) -> dict[str, Any]:
        """Every section of the Exp, the model's included (what ``from_dict`` rebuilds the Exp from)."""
        return {**self.sections, MODEL_SECTION: self.model}

    @property
    def ema_path(self) -> Path | None:
        """The EMA weights to deploy instead of model.safetensors' (None: it has none)."""
        path = self.folder / TRAINER_STATE / EMA_FILE
        return path if path.is_file() else None

    def policy_info(self, policy: str | None = None, model: str | None = None) -> PolicyInfo:
        """What a server announces of it, from its saved configs alone (no model built)."""
        vlm = self.model.get("vlm", {})
        return self.dataset.policy_info(policy or self.policy, model or self.exp, int(self.model.get("horizon", 1)),
                                        int(vlm.get("image_size", 224) if isinstance(vlm, dict) else 224))


def checkpoint_json(exp: str, exp_overrides: list[str], config: dict[str, Any], policy: str,
                    architecture: dict[str, Any] | None, dataset: DatasetInfo,
                    datasets: list[DatasetInfo] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """(exp.json, config.json) of a checkpoint of an Exp (``config``: all its sections as plain JSON): the model
    section goes to config.json, the others to exp.json; ``datasets`` (a run of several, the first ``dataset``)
    goes to exp.json too."""
    sections = {k: v for k, v in config.items() if k != MODEL_SECTION}
    exp_json = {"exp": exp, "exp_overrides": list(exp_overrides), "config": sections, "dataset": to_dict(dataset)}
    if datasets and len(datasets) > 1:
        if to_dict(datasets[0]) != exp_json["dataset"]:
            raise ValueError("checkpoint_json: datasets[0] must be the dataset")
        exp_json["datasets"] = [to_dict(d) for d in datasets]
    return exp_json, {"policy": policy, MODEL_SECTION: config[MODEL_SECTION], "architecture": architecture}


def read_checkpoint(folder: str | Path, verify: bool = False) -> Checkpoint:
    """Read a checkpoint folder once it passes, in this order: its files match its manifest (sizes; with ``verify``
    the sha256 too: :func:`~dexvla.checkpoint_files.check_manifest`); no JSON of it, nor of a local HF folder its
    config names, names custom code (``auto_map``); exp.json and config.json hold what they must; exp.json's
    dataset dims agree with norm_stats.json. CheckpointError (one line, naming the file and field) otherwise."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingCheckpointFile(f"{folder}: not a checkpoint folder")
    check_manifest(folder, verify=verify)
    refuse_custom_code(folder)
    exp_json = read_json_file(folder, EXP_FILE)
    model_json = read_json_file(folder, CONFIG_FILE)
    for named in _named_folders(exp_json, model_json):
        refuse_custom_code(named)
    exp_path, config_path = folder / EXP_FILE, folder / CONFIG_FILE
    config = _field(exp_json, "config", dict, exp_path)
    overrides = exp_json.get("exp_overrides")
    if overrides is not None and not (isinstance(overrides, list) and all(isinstance(m, str) for m in overrides)):
        raise CheckpointError(f"{exp_path}: exp_overrides must be a list of method names, got {overrides!r}")
    policy = _field(model_json, "policy", str, config_path)
    if not policy:
        raise CheckpointError(f"{config_path}: policy is empty (expected a policy name)")
    architecture = model_json.get("architecture")
    if architecture is not None and not isinstance(architecture, dict):
        raise CheckpointError(f"{config_path}: architecture must be an object, got {type(architecture).__name__}")
    try:
        dataset = from_dict(DatasetInfo, _field(exp_json, "dataset", dict, exp_path), f"{exp_path}: dataset",
                            base=DatasetInfo.empty())
        infos = _datasets(exp_json, dataset, exp_path)
        datasets = []
        for i, info in enumerate(infos):
            path = folder / (NORM_STATS_FILE if len(infos) == 1 else stats_file(i, info.name))
            stats = NormStats.load(path)
            _check_dims(info, stats, exp_path, path, "dataset" if len(infos) == 1 else f"datasets[{i}]")
            datasets.append((info, stats))
    except (DexdataError, ValueError) as e:
        raise CheckpointError(str(e)) from None
    return Checkpoint(folder=folder, exp=str(exp_json.get("exp") or ""), exp_overrides=overrides,
                      sections={k: v for k, v in config.items() if k != MODEL_SECTION}, policy=policy,
                      model=_field(model_json, MODEL_SECTION, dict, config_path), architecture=architecture,
                      dataset=dataset, stats=datasets[0][1], datasets=datasets)


def _datasets(exp_json: dict[str, Any], dataset: DatasetInfo, exp_path: Path) -> list[DatasetInfo]:
    """exp.json's ``datasets`` (a run of several: each with a distinct name, the first equal to ``dataset``), else
    ``[dataset]``."""
    raw = exp_json.get("datasets")
    if raw is None:
        return [dataset]
    if not isinstance(raw, list) or len(raw) < 2:
        raise CheckpointError(f"{exp_path}: datasets must be a list of two or more datasets, got {raw!r:.80}")
    infos = [from_dict(DatasetInfo, d, f"{exp_path}: datasets[{i}]", base=DatasetInfo.empty())
             for i, d in enumerate(raw)]
    names = [d.name for d in infos]
    for i, name in enumerate(names):
        if not name or not DATASET_NAME.fullmatch(name) or name in names[:i]:
            raise CheckpointError(f"{exp_path}: datasets[{i}].name must be a distinct dataset name, got {name!r}")
    if to_dict(infos[0]) != to_dict(dataset):
        raise CheckpointError(f"{exp_path}: datasets[0] differs from dataset (the first dataset is the one "
                              f"served by default: the two must be equal)")
    return infos


def _field(doc: dict[str, Any], key: str, kind: type, path: Path) -> Any:
    """``doc[key]``, which must be a ``kind``; CheckpointError naming the file and the field otherwise."""
    if key not in doc:
        raise CheckpointError(f"{path}: lacks the {key!r} field")
    if not isinstance(doc[key], kind):
        raise CheckpointError(f"{path}: {key} must be a{'n object' if kind is dict else ' string'}, "
                              f"got {type(doc[key]).__name__}")
    return doc[key]


def _check_dims(dataset: DatasetInfo, stats: NormStats, exp_path: Path, stats_path: Path,
                where: str = "dataset") -> None:
    """The dataset's dims agree with the statistics (``state_dim`` with the state ones, ``action_dim`` with the
    action ones), which must include the actions'."""
    if "action" not in stats.stats:
        raise CheckpointError(f"{stats_path}: no 'action' statistics")
    for key, name, dim in (("state", "state_dim", dataset.state_dim), ("action", "action_dim", dataset.action_dim),
                           ("stored_action", "action_dim", dataset.action_dim)):
        if key in stats.stats and stats.stats[key].dim != dim:
            raise CheckpointError(f"{exp_path}: {where}.{name} is {dim}, but {stats_path} holds {key} statistics of "
                                  f"{stats.stats[key].dim} dims: the two files do not belong together")


def _named_folders(exp_json: dict[str, Any], model_json: dict[str, Any]) -> list[Path]:
    """The local HF folders a checkpoint's config names (LLM, vision tower, tokenizer) that exist here."""
    model = model_json.get(MODEL_SECTION)
    vlm = model.get("vlm", {}) if isinstance(model, dict) else {}
    tok = exp_json.get("config", {}).get("tokenizer", {}) if isinstance(exp_json.get("config"), dict) else {}
    names = [vlm.get("llm"), vlm.get("vision")] if isinstance(vlm, dict) else []
    names.append(tok.get("path") if isinstance(tok, dict) else None)
    return [Path(n) for n in names if isinstance(n, str) and n and Path(n).is_dir()]
