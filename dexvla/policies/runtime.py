"""The in-process policy: a checkpoint behind ``reset()`` / ``act(observation) -> ActionChunk``.

``act`` runs the same stages as training, in the same code: the observation's state goes through the
Exp's transforms (normalize, pad), the processor tokenizes the prompt and stacks the views, the model
predicts a normalized chunk, and ``pipeline.inverse`` maps it back to the dataset's action space: actions as
the dataset recorded them, ready for the controller it names; the chunk's meaning is the dataset's.

Before anything of a checkpoint is loaded, :func:`check_checkpoint` refuses a folder that is damaged (its
manifest), names custom code, or whose exp.json disagrees with its norm stats: a refusal at load time, one
line (:class:`~dexvla.train.checkpoint.CheckpointError`), instead of a failure of every request.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..data.errors import DexdataError
from ..data.stats import NORM_STATS_FILE, NormStats
from ..data.transforms import PadDims
from ..fields import from_dict
from ..models.tokenizer import load_tokenizer
from ..train import checkpoint as ckpt
from ..train.checkpoint import CheckpointError
from .base import VLAPolicy, build_policy, policy_class
from .graphed import GRAPHABLE, GraphedPredict
from .types import ACTION_MEANINGS, ActionChunk, Observation, PolicyInfo

__all__ = ["ACTION_MEANINGS", "ActionChunk", "CheckpointError", "Observation", "Policy", "PolicyInfo",
           "check_checkpoint", "resolve_device"]


def _named_folders(exp_json: dict[str, Any], model_json: dict[str, Any]) -> list[Path]:
    """The local HF folders a checkpoint's config names (LLM, vision tower, tokenizer) that exist here."""
    vlm = model_json.get("model", {}).get("vlm", {}) if isinstance(model_json.get("model"), dict) else {}
    tok = exp_json.get("config", {}).get("tokenizer", {}) if isinstance(exp_json.get("config"), dict) else {}
    names = [vlm.get("llm"), vlm.get("vision")] if isinstance(vlm, dict) else []
    names.append(tok.get("path") if isinstance(tok, dict) else None)
    return [Path(n) for n in names if isinstance(n, str) and n and Path(n).is_dir()]


def check_checkpoint(folder: str | Path, verify: bool = False) -> tuple[dict[str, Any], dict[str, Any], NormStats]:
    """What a checkpoint folder must pass before anything in it is loaded, in this order: its files match its
    manifest (sizes; with ``verify`` the sha256 too: :func:`~dexvla.train.checkpoint.check_manifest`); no JSON of
    it, nor of a local HF folder its config names, names custom code (``auto_map``); exp.json's dataset dims
    agree with norm_stats.json (``state_dim`` with the state statistics, ``action_dim`` with the action ones).
    Returns (exp.json, config.json, norm stats); raises CheckpointError (one line) otherwise."""
    from ..exp.base import DatasetInfo

    folder = Path(folder)
    if not folder.is_dir():
        raise ckpt.MissingCheckpointFile(f"{folder}: not a checkpoint folder")
    ckpt.check_manifest(folder, verify=verify)
    ckpt.refuse_custom_code(folder)
    exp_json = ckpt.read_json_file(folder, ckpt.EXP_FILE)
    model_json = ckpt.read_json_file(folder, ckpt.CONFIG_FILE)
    for named in _named_folders(exp_json, model_json):
        ckpt.refuse_custom_code(named)
    exp_path, stats_path = folder / ckpt.EXP_FILE, folder / NORM_STATS_FILE
    if not isinstance(exp_json.get("dataset"), dict):
        raise CheckpointError(f"{exp_path}: lacks the 'dataset' section")
    ds = from_dict(DatasetInfo, exp_json["dataset"], f"{exp_path}: dataset", base=DatasetInfo({}, 0, 0, [], [], 0.0))
    try:
        stats = NormStats.load(stats_path)
    except DexdataError as e:
        raise CheckpointError(str(e)) from None
    if "action" not in stats.stats:
        raise CheckpointError(f"{stats_path}: no 'action' statistics")
    for key, field, dim in (("state", "state_dim", ds.state_dim), ("action", "action_dim", ds.action_dim)):
        if key in stats.stats and stats.stats[key].dim != dim:
            raise CheckpointError(f"{exp_path}: dataset.{field} is {dim}, but {stats_path} holds {key} statistics of "
                                  f"{stats.stats[key].dim} dims: the two files do not belong together")
    return exp_json, model_json, stats


def resolve_device(device: str) -> torch.device:
    """``auto`` (CUDA when there is a GPU, else the CPU), ``cpu``, ``cuda`` or ``cuda:N``; a ValueError naming the
    device otherwise, or when CUDA is asked for without one."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise ValueError(f"device {device!r}: not a device (auto, cpu, cuda or cuda:N)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but CUDA is not available (this torch build or host has no GPU)")
    return dev


class Policy:
    """A trained dexvla checkpoint, ready to act. Build with :meth:`from_checkpoint`."""

    def __init__(self, model: VLAPolicy, exp: Any, dataset: dict[str, Any], tokenizer: Any, stats: NormStats,
                 seed: int = 0, cuda_graphs: bool = True):
        from ..exp.base import DatasetInfo

        self.model = model.eval()
        self.exp = exp
        self.dataset = from_dict(DatasetInfo, dataset, "exp.json dataset", base=DatasetInfo({}, 0, 0, [], [], 0.0))
        self.cameras = dict(self.dataset.cameras)  # name -> dataset key, in model order
        self.pipeline = exp.build_pipeline(stats, self.dataset)
        pads = [st for st in self.pipeline.stages if isinstance(st, PadDims)]
        if len(pads) != 1:
            raise ValueError("the Exp's pipeline must hold one PadDims stage")
        self.pad = pads[0]
        self.processor = exp.build_processor(tokenizer, model, list(self.cameras.values()))
        self.generator = torch.Generator(device=model.device).manual_seed(seed)
        self.gripper_dims = list(self.dataset.non_delta_dims)
        self.use_graphs = cuda_graphs and model.device.type == "cuda" and model.name in GRAPHABLE
        self.graphs: dict[tuple, GraphedPredict] = {}

    @classmethod
    def from_checkpoint(cls, folder: str | Path, device: str = "auto", seed: int = 0, cuda_graphs: bool = True,
                        dtype: torch.dtype | None = None, verify: bool = False) -> Policy:
        """Load a checkpoint folder (safetensors + JSON only) once :func:`check_checkpoint` passes it (``verify``:
        every file's sha256 against the manifest too); EMA weights are used when it has them. On a GPU the model
        runs in ``dtype`` (default bf16) and, where it can, as captured CUDA graphs. A refused checkpoint raises
        CheckpointError (one line, naming the file)."""
        from ..exp.base import load_exp

        folder = Path(folder)
        _, model_json, stats = check_checkpoint(folder, verify=verify)
        exp, saved = load_exp(folder, import_modules=not verify)  # a checkpoint verified is not trusted
        tokenizer = load_tokenizer(folder)
        cls_ = policy_class(model_json.get("policy", ""))
        cfg = from_dict(cls_.config_class, model_json.get("model", {}), f"{folder / 'config.json'}: model")
        exp.model = cfg
        model = build_policy(cfg, tokenizer, arch=model_json.get("architecture"))
        ckpt.load_model_weights(folder, model)
        if (folder / ckpt.TRAINER_STATE / ckpt.EMA_FILE).exists():  # deploy the averaged weights
            ema = ckpt.load_trainer_state(folder, restore_rng=False)["ema"]
            model.load_state_dict(ema, strict=True)
        dev = resolve_device(device)
        model.to(dev, dtype=dtype or (torch.bfloat16 if dev.type == "cuda" else torch.float32))
        return cls(model, exp, saved["dataset"], tokenizer, stats, seed=seed, cuda_graphs=cuda_graphs)

    @property
    def horizon(self) -> int:
        return self.model.cfg.horizon

    @property
    def image_size(self) -> int:
        return self.model.cfg.vlm.image_size

    @property
    def stateful(self) -> bool:
        """Whether the policy carries state between steps of an episode (MemoryVLA's memory)."""
        return self.model.stateful

    def info(self) -> PolicyInfo:
        name = self.exp.to_json()["exp"] if self.exp is not None else self.model.name
        return self.dataset.policy_info(self.model.name, name, self.horizon, self.image_size, self.stateful)

    def reset(self) -> None:
        """A new episode (clears MemoryVLA's memory)."""
        self.model.reset()

    def session_state(self) -> Any:
        """The per-episode state to park while another episode runs (``None`` for stateless policies)."""
        return self.model.session_state()

    def load_session_state(self, state: Any) -> None:
        self.model.load_session_state(state)

    def _images(self, images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {}
        for name, key in self.cameras.items():
            if key in images:
                out[key] = images[key]
            elif name in images:
                out[key] = images[name]
            else:
                raise KeyError(f"observation lacks camera {name!r} (key {key!r}); it has {sorted(images)}")
        return out

    def batch(self, observations: list[Observation]) -> dict[str, Any]:
        """The model batch for a list of observations (the training stages, minus the action targets)."""
        samples = []
        for obs in observations:
            state = np.asarray(obs.state, dtype=np.float32).reshape(-1)
            if state.shape[0] != self.dataset.state_dim:
                raise ValueError(f"state has {state.shape[0]} dims, the policy was trained on {self.dataset.state_dim}")
            sample = self.pipeline({"state": state, "images": self._images(obs.images), "prompt": obs.prompt})
            sample["action_dim_mask"] = self.pad.mask(self.dataset.action_dim)
            sample = self.processor(sample)
            if obs.step is not None:
                sample["frame"] = np.int64(obs.step)
            samples.append(sample)
        return self.processor.collate(samples, pad_to=self.processor.max_length if self.use_graphs else None)

    def _predict(self, batch: dict[str, Any]) -> torch.Tensor:
        if not self.use_graphs:
            return self.model.predict(batch, generator=self.generator)
        key = tuple(batch["input_ids"].shape)
        if key not in self.graphs:
            self.graphs[key] = GraphedPredict(self.model, batch)
        return self.graphs[key](batch, generator=self.generator)

    @torch.no_grad()
    def act_batch(self, observations: list[Observation]) -> list[ActionChunk]:
        batch = self.batch(observations)
        pred = self._predict(batch).float().cpu().numpy()
        chunks = []
        for i, obs in enumerate(observations):
            raw = self.pipeline.inverse({"actions": pred[i], "state": np.asarray(obs.state, np.float32).reshape(-1),
                                         "action_dim_mask": batch["action_dim_mask"][i].numpy()})
            chunks.append(ActionChunk(np.asarray(raw["actions"], dtype=np.float32), self.dataset.action_meaning,
                                      self.gripper_dims))
        return chunks

    def act(self, obs: Observation) -> ActionChunk:
        return self.act_batch([obs])[0]
