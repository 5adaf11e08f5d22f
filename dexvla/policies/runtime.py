"""The in-process policy: a checkpoint behind ``reset()`` / ``act(observation) -> ActionChunk``.

``act`` runs the same stages as training, in the same code: the observation's state goes through the
Exp's transforms (normalize, pad), the processor tokenizes the prompt and stacks the views, the model
predicts a normalized chunk, and ``pipeline.inverse`` maps it back to the dataset's action space: actions as
the dataset recorded them, ready for the controller it names; the chunk's meaning is the dataset's, and its
gripper dims are clipped to the range the dataset's grippers span (:func:`gripper_range`).

A checkpoint trained on several datasets serves one of them (``from_checkpoint(dataset=...)``, ``dexvla serve
--dataset``; default the first): ``info()``, the state's dims, the chunk's meaning and grippers are that dataset's.
The stats that normalize an observation and denormalize its chunk are those of the dataset its prompt comes from,
among the checkpoint's datasets that match the served one (same robot, dims, cameras, meaning, grippers and
controller: one robot's tasks, e.g.); a prompt no such dataset holds takes the served dataset's.

Before anything of a checkpoint is loaded, :func:`~dexvla.policies.checkpoint.read_checkpoint` refuses a folder
that is damaged (its manifest), names custom code, or whose exp.json disagrees with its norm stats: a refusal at
load time, one line (:class:`~dexvla.checkpoint_files.CheckpointError`), instead of a failure of every request.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..checkpoint_files import CheckpointError
from ..data.stats import NormStats
from ..data.transforms import PadDims, Pipeline
from ..models.rtc import soft_mask
from ..models.tokenizer import load_tokenizer
from ..models.weights import load_model_weights, read_tensors
from .base import VLAPolicy
from .checkpoint import Checkpoint, read_checkpoint
from .graphed import GRAPHABLE, GraphedPredict
from .recipe import Recipe, checkpoint_recipe
from .registry import build_policy
from .types import ACTION_MEANINGS, ActionChunk, DatasetInfo, Observation, PolicyInfo

log = logging.getLogger("dexvla.policy")

__all__ = ["ACTION_MEANINGS", "ActionChunk", "CheckpointError", "Observation", "Policy", "PolicyInfo",
           "gripper_range", "resolve_device"]


def gripper_range(stats: NormStats, dims: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the dataset's gripper dims ``dims``: the smallest and largest value its actions hold there
    (the action statistics' min and max; grippers stay absolute in every action mode), i.e. the dataset's own
    convention, 0 (closed) .. 1 (open) in a twin's data. A predicted chunk's grippers are clipped to it."""
    action = stats.stats["action"]
    return (np.asarray(action.min, np.float32)[dims], np.asarray(action.max, np.float32)[dims])


def _prompt_key(prompt: str) -> str:
    """A prompt as datasets are told apart by it: case and runs of spaces do not count."""
    return " ".join(str(prompt).lower().split())


def interchangeable(a: DatasetInfo, b: DatasetInfo) -> bool:
    """Whether a server of dataset ``a`` may act with ``b``'s stats: the same robot, dims, cameras, action meaning,
    grippers and controller (what ``/v1/info`` announces of ``a`` holds for ``b``'s chunks too)."""
    return (a.robot, a.state_dim, a.action_dim, list(a.cameras), a.action_meaning, a.gripper_dims, a.controller) == \
        (b.robot, b.state_dim, b.action_dim, list(b.cameras), b.action_meaning, b.gripper_dims, b.controller)


@dataclass
class DatasetStages:
    """The inference stages of one training dataset: its pipeline (its stats and arm layout), the pipeline's PadDims
    stage, its grippers' range and its prompts."""

    info: DatasetInfo
    pipeline: Pipeline
    pad: PadDims
    gripper_low: np.ndarray
    gripper_high: np.ndarray
    prompts: frozenset[str]

    @classmethod
    def build(cls, recipe: Recipe, info: DatasetInfo, stats: NormStats) -> DatasetStages:
        pipeline = recipe.build_pipeline(stats, info)
        pads = [st for st in pipeline.stages if isinstance(st, PadDims)]
        if len(pads) != 1:
            raise ValueError("the Exp's pipeline must hold one PadDims stage")
        low, high = gripper_range(stats, info.gripper_dims)
        return cls(info, pipeline, pads[0], low, high, frozenset(_prompt_key(p) for p in info.prompts))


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
        raise ValueError(f"device {device!r} asked for, but CUDA is not available "
                         "(this torch build or host has no GPU)")
    return dev


class Policy:
    """A trained dexvla checkpoint, ready to act. Build with :meth:`from_checkpoint`; ``recipe`` (the Exp, or a
    :class:`~dexvla.policies.recipe.SavedRecipe`) builds its inference stages, ``name`` is what trained it."""

    def __init__(self, model: VLAPolicy, recipe: Recipe, dataset: DatasetInfo, tokenizer: Any, stats: NormStats,
                 seed: int = 0, cuda_graphs: bool = True, name: str = "",
                 others: Sequence[tuple[DatasetInfo, NormStats]] = ()):
        """``dataset`` and ``stats``: the dataset served; ``others``: the checkpoint's other datasets, of which those
        :func:`interchangeable` with it are picked by an observation's prompt."""
        self.model = model.eval()
        self.recipe = recipe
        self.name = name or model.name
        self.dataset = dataset
        self.cameras = dict(dataset.cameras)  # name -> dataset key, in model order
        self.stages = [DatasetStages.build(recipe, dataset, stats)] + [
            DatasetStages.build(recipe, info, st) for info, st in others if interchangeable(dataset, info)]
        self.pipeline, self.pad = self.stages[0].pipeline, self.stages[0].pad
        self.processor = recipe.build_processor(tokenizer, model, list(self.cameras.values()))
        self.generator = torch.Generator(device=model.device).manual_seed(seed)
        self.gripper_dims = dataset.gripper_dims
        self.gripper_low, self.gripper_high = self.stages[0].gripper_low, self.stages[0].gripper_high
        if len(self.stages) > 1:
            log.info("serving dataset %s; by their prompts also %s", dataset.name,
                     ", ".join(st.info.name for st in self.stages[1:]))
        self.use_graphs = cuda_graphs and model.device.type == "cuda" and model.name in GRAPHABLE
        self.graphs: dict[tuple, GraphedPredict] = {}

    @classmethod
    def from_checkpoint(cls, folder: str | Path | Checkpoint, device: str = "auto", seed: int = 0,
                        cuda_graphs: bool = True, dtype: torch.dtype | None = None, verify: bool = False,
                        dataset: str = "") -> Policy:
        """Load a checkpoint folder (safetensors + JSON only) once :func:`~dexvla.policies.checkpoint.read_checkpoint`
        passes it (``verify``: every file's sha256 against the manifest too, and nothing the checkpoint names is
        imported); EMA weights are used when it has them. On a GPU the model runs in ``dtype`` (default bf16) and,
        where it can, as captured CUDA graphs. ``dataset``: which of the datasets it trained on it serves, by name
        or robot ("": the first; :meth:`~dexvla.policies.checkpoint.Checkpoint.serving`). A refused checkpoint
        raises CheckpointError (one line, naming the file). ``folder`` may be the Checkpoint that
        read_checkpoint(folder, verify) already returned: it is not read again."""
        ck = folder if isinstance(folder, Checkpoint) else read_checkpoint(folder, verify=verify)
        ck = ck.serving(dataset)
        recipe = checkpoint_recipe(ck, import_modules=not verify)  # a checkpoint verified is not trusted
        tokenizer = load_tokenizer(ck.folder)
        model = build_policy(recipe.model, tokenizer, arch=ck.architecture)
        load_model_weights(ck.folder, model)
        if ck.ema_path is not None:  # deploy the averaged weights
            model.load_state_dict(read_tensors(ck.ema_path), strict=True)
        dev = resolve_device(device)
        model.to(dev, dtype=dtype or (torch.bfloat16 if dev.type == "cuda" else torch.float32))
        others = [(info, st) for info, st in ck.datasets if info is not ck.dataset]
        return cls(model, recipe, ck.dataset, tokenizer, ck.stats, seed=seed, cuda_graphs=cuda_graphs, name=ck.exp,
                   others=others)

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
        return self.dataset.policy_info(self.model.name, self.name, self.horizon, self.image_size, self.stateful,
                                        rtc=self.model.inpaints)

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

    def stages_for(self, obs: Observation) -> DatasetStages:
        """The stages an observation goes through: those of the dataset its prompt comes from (the served dataset
        first; see the module's doc), else the served dataset's."""
        if len(self.stages) > 1:
            key = _prompt_key(obs.prompt)
            for st in self.stages:
                if key in st.prompts:
                    return st
        return self.stages[0]

    def batch(self, observations: list[Observation]) -> dict[str, Any]:
        """The model batch for a list of observations (the training stages, minus the action targets), each through
        its :meth:`stages_for`. Where an observation carries a real-time chunking prefix (and the model inpaints),
        the prefix goes through the same stages as training targets and becomes the batch's ``rtc_target`` /
        ``rtc_weights``."""
        stages = [self.stages_for(o) for o in observations]
        guided = self.model.inpaints and any(o.prefix is not None for o in observations)
        samples = []
        for obs, st in zip(observations, stages):
            state = np.asarray(obs.state, dtype=np.float32).reshape(-1)
            if state.shape[0] != self.dataset.state_dim:
                raise ValueError(f"state has {state.shape[0]} dims, the policy was trained on {self.dataset.state_dim}")
            raw = {"state": state, "images": self._images(obs.images), "prompt": obs.prompt}
            if guided:  # observations without a prefix get weight 0
                raw["actions"] = obs.prefix if obs.prefix is not None else np.zeros((1, self.dataset.action_dim))
            sample = st.pipeline(raw)
            sample["action_dim_mask"] = st.pad.mask(self.dataset.action_dim)
            sample = self.processor(sample)
            if obs.step is not None:
                sample["frame"] = np.int64(obs.step)
            samples.append(sample)
        batch = self.processor.collate(samples, pad_to=self.processor.max_length if self.use_graphs else None)
        if guided:
            weights = torch.zeros(batch["actions"].shape)
            for i, obs in enumerate(observations):
                if obs.prefix is not None:
                    k = min(len(obs.prefix), self.horizon)
                    mask = soft_mask(self.horizon, min(obs.delay, k), k)
                    weights[i] = mask[:, None] * batch["action_dim_mask"][i].float()
            batch["rtc_target"] = batch.pop("actions").to(self.model.device)
            batch["rtc_weights"] = weights.to(self.model.device)
            batch.pop("action_is_pad", None)
        return batch

    def _predict(self, batch: dict[str, Any]) -> torch.Tensor:
        if not self.use_graphs or "rtc_target" in batch:  # guidance needs gradients: not a captured graph
            return self.model.predict(batch, generator=self.generator)
        key = tuple(batch["input_ids"].shape)
        if key not in self.graphs:
            self.graphs[key] = GraphedPredict(self.model, batch)
        return self.graphs[key](batch, generator=self.generator)

    @torch.no_grad()
    def act_batch(self, observations: list[Observation]) -> list[ActionChunk]:
        batch = self.batch(observations)
        stages = [self.stages_for(o) for o in observations]  # (the ones the batch went through)
        pred = self._predict(batch).float().cpu().numpy()
        chunks = []
        for i, (obs, st) in enumerate(zip(observations, stages)):
            raw = st.pipeline.inverse({"actions": pred[i], "state": np.asarray(obs.state, np.float32).reshape(-1),
                                       "action_dim_mask": batch["action_dim_mask"][i].numpy()})
            actions = np.array(raw["actions"], dtype=np.float32)
            actions[:, self.gripper_dims] = np.clip(actions[:, self.gripper_dims], st.gripper_low, st.gripper_high)
            chunks.append(ActionChunk(actions, self.dataset.action_meaning, list(self.gripper_dims)))
        return chunks

    def act(self, obs: Observation) -> ActionChunk:
        return self.act_batch([obs])[0]
