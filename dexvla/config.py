"""The experiment's config sections (``trainer``, ``optimizer``, ``data``, ``action``, ``augment``, ``tokenizer``,
``inference``) and the values their fields allow. A leaf: it imports nothing of dexvla but :mod:`dexvla.fields` (and
the light client's action words),
so the training loop, the data transforms and the server take their settings and defaults from here without
loading the experiment layer (the policy's own section is its ``<Name>Config`` in dexvla.policies).

Every field is documented by its line in its class's ``Args:`` block (what ``--print-config`` and an Exp
script's ``--help`` show; tests/dexvla/test_config_docs.py proves every field has one), every field is read
somewhere (tests/examples/test_vla_examples.py proves it), and each default lives here once: the server's
(:class:`~dexvla.serve.server.ServeConfig`) are the inference section's.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from pathlib import PurePath
from typing import Any

# how actions become model targets (data.transforms.DeltaActions): the light client's words, defined there once (it
# integrates served chunks with them)
from dexvla_client.actions import ACTION_MODES
from dexvla_client.openpi_keys import check_map, resolve_keys

from .fields import Config

class ConfigError(ValueError):
    """Settings of a run that cannot work together, found once the run starts (its data read): the message names the
    fields; an Exp script prints it as one line (``error: ...``) and exits 2."""


AUTO_MODE = "auto"  # action.mode: the mode the dataset's action_meaning calls for (data.meaning.resolve_action_mode)
NORM_METHODS = ("quantile", "minmax", "zscore")  # data.transforms.Normalize
PAD_MODES = ("last", "zero")  # what fills a chunk past an episode's end (data.transforms.Chunk)
PRECISIONS = ("auto", "fp32", "bf16")
STRATEGIES = ("ddp", "fsdp")
SCHEDULES = ("cosine", "linear", "constant")
COMPILE_MODES = ("auto", "blocks", "none")
IMAGE_TOKEN = "<image>"  # where a prompt template's images go (a special token of every dexvla tokenizer)
DEFAULT_TEMPLATE = IMAGE_TOKEN + "\nWhat action should the robot take to {prompt}?"


def _check(name: str, value: object, allowed: tuple) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


@dataclass
class TrainerConfig(Config):
    """The training loop. The global batch is batch_size x grad_accum x processes.

    Args:
        output_dir: folder of the run's checkpoints, metrics.jsonl and norm stats ("": runs/<Exp class name>).
        max_steps: optimizer steps to train for (>= 1).
        batch_size: samples per micro-batch on each process (>= 1).
        grad_accum: micro-batches per optimizer step (>= 1).
        max_grad_norm: clip the global gradient L2 norm to this (0: no clipping).
        log_every: steps between metrics lines (metrics.jsonl, TensorBoard, progress) (>= 1).
        save_every: steps between checkpoints; the last step is always saved (>= 1).
        save_total_limit: checkpoints kept, the oldest deleted first (0: keep every checkpoint).
        seed: seed of the initial weights, the data order and every RNG.
        device: auto (CUDA when there is a GPU) | cpu | cuda.
        precision: auto (bf16 autocast on a GPU, fp32 on the CPU) | fp32 | bf16.
        strategy: ddp | fsdp (shards each LLM/vision/expert layer; for models that do not fit one GPU).
        compile: auto (blocks on CUDA unless FSDP shards them; none on the CPU) | blocks (each layer) | none.
        ema_decay: EMA of the weights per step, in [0, 1) (0: none; else the checkpoint's weights are the EMA's), warmed
            up as min(ema_decay, (1 + step) / (10 + step)) so early checkpoints are not mostly the initial weights.
        tensorboard: also log to output_dir/tensorboard (needs the tensorboard package; a warning if it is missing).
        progress: show progress: a bar on a terminal, a plain line every few seconds in a log file.
    """

    output_dir: str = ""
    max_steps: int = 10_000
    batch_size: int = 8
    grad_accum: int = 1
    max_grad_norm: float = 1.0
    log_every: int = 10
    save_every: int = 1_000
    save_total_limit: int = 2
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"
    strategy: str = "ddp"
    compile: str = "auto"
    ema_decay: float = 0.0
    tensorboard: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        _check("trainer.precision", self.precision, PRECISIONS)
        _check("trainer.strategy", self.strategy, STRATEGIES)
        _check("trainer.compile", self.compile, COMPILE_MODES)
        for name in ("max_steps", "batch_size", "grad_accum", "log_every", "save_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"trainer.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"trainer.ema_decay must be in [0, 1), got {self.ema_decay}")


@dataclass
class OptimizerConfig(Config):
    """AdamW with linear warmup then a cosine (or linear / constant) schedule down to ``lr * min_lr_ratio``.

    Args:
        lr: peak learning rate of every module whose own rate is None.
        weight_decay: AdamW decoupled weight decay of matrices (biases and norms get none).
        betas: AdamW's two moment decay rates [beta1, beta2].
        eps: AdamW's epsilon.
        warmup_steps: steps of linear warmup from 0 to the peak rate.
        schedule: cosine | linear | constant, after the warmup.
        min_lr_ratio: the rate at max_steps as a fraction of the peak (cosine and linear).
        vision_lr: peak rate of the vision tower (None: lr).
        projector_lr: peak rate of the vision-to-LLM projector (None: lr).
        llm_lr: peak rate of the LLM (None: lr).
        head_lr: peak rate of the action head (None: lr).
    """

    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    eps: float = 1e-8
    warmup_steps: int = 0
    schedule: str = "cosine"
    min_lr_ratio: float = 0.1
    vision_lr: float | None = None
    projector_lr: float | None = None
    llm_lr: float | None = None
    head_lr: float | None = None

    def __post_init__(self) -> None:
        _check("optimizer.schedule", self.schedule, SCHEDULES)
        if len(self.betas) != 2:
            raise ValueError(f"optimizer.betas must hold two numbers, got {self.betas}")


DATASET_FIELDS = ("path", "weight", "name", "pad_index", "state_index", "image_keys")  # a data.datasets entry's keys
DATASET_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")  # a dataset's name: its stats file is named after it


@dataclass(frozen=True)
class DatasetEntry:
    """One dataset of a run: an entry of ``data.datasets`` (or ``data.dataset_path``, the one-dataset form), checked
    and with its defaults filled in (:meth:`DataConfig.entries`).

    Args:
        path: the Dexdata folder.
        weight: its share of the samples drawn (> 0; shares are weight / sum of weights).
        name: what checkpoints, their norm stats files and serving (`dexvla serve --dataset`) call it (default: the
            folder's name, made unique with -2, -3, ...).
        pad_index: the slots of the model's padded action vector its action dims go to ([]: action.pad_index, else
            its arm layout from meta.json: one arm in the first half, two arms one per half).
        state_index: the same for its state dims ([]: pad_index when the state has as many dims as the actions, else
            the state's arm layout).
        image_keys: its cameras (names or jsonl keys) in model order ([]: data.image_keys, else every camera).
    """

    path: str
    weight: float = 1.0
    name: str = ""
    pad_index: tuple[int, ...] = ()
    state_index: tuple[int, ...] = ()
    image_keys: tuple[str, ...] = ()

    @classmethod
    def parse(cls, raw: Any, where: str) -> DatasetEntry:
        """An entry from its JSON object; ValueError naming ``where.<key>`` and the value at fault."""
        if not isinstance(raw, dict):
            raise ValueError(f"{where} must be an object {{\"path\", \"weight\", ...}}, got {raw!r}")
        unknown = sorted(set(raw) - set(DATASET_FIELDS))
        if unknown:
            raise ValueError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(DATASET_FIELDS)})")
        path = raw.get("path")
        if not isinstance(path, str) or not path:
            raise ValueError(f"{where}.path must be a Dexdata folder, got {path!r}")
        weight = raw.get("weight", 1.0)
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(weight):
            raise ValueError(f"{where}.weight must be a number, got {weight!r}")
        if weight <= 0:
            raise ValueError(f"{where}.weight must be > 0, got {weight!r}")
        name = raw.get("name", "")
        if not isinstance(name, str) or (name and not DATASET_NAME.fullmatch(name)):
            raise ValueError(f"{where}.name must be letters, digits, _ . - (not starting with . or -), got {name!r}")
        lists = {}
        for key, kind in (("pad_index", int), ("state_index", int), ("image_keys", str)):
            val = raw.get(key, [])
            if not isinstance(val, list) or not all(isinstance(v, kind) and not isinstance(v, bool) for v in val):
                raise ValueError(f"{where}.{key} must be a list of {'integers' if kind is int else 'strings'}, "
                                 f"got {val!r}")
            if kind is int and (any(v < 0 for v in val) or len(set(val)) != len(val)):
                raise ValueError(f"{where}.{key} must hold distinct slots >= 0, got {val!r}")
            lists[key] = tuple(val)
        return cls(path=path, weight=float(weight), name=name, **lists)


@dataclass
class DataConfig(Config):
    """The Dexdata dataset(s) to train on: one (``dataset_path``) or several in one run, drawn by weight
    (``datasets``).

    Args:
        dataset_path: the Dexdata folder (`dostwins collect` or `dexvla data generate` make one): the one-dataset form
            of datasets (set one of the two).
        datasets: several Dexdata folders trained on in one run, each {"path", "weight" (> 0, default 1: its share of
            the samples), "name", "pad_index", "state_index", "image_keys"} (dexvla.config.DatasetEntry); each keeps
            its own norm stats and arm layout. The first is what a checkpoint serves by default ([]: dataset_path).
        image_keys: camera names or jsonl keys the model reads, in model order ([]: every camera of the dataset).
        num_workers: DataLoader worker processes decoding samples (0: in the training process).
    """

    dataset_path: str = ""
    datasets: list[dict[str, Any]] = field(default_factory=list)
    image_keys: list[str] = field(default_factory=list)
    num_workers: int = 2

    def __post_init__(self) -> None:
        if self.dataset_path and self.datasets:
            raise ValueError("data.dataset_path and data.datasets are both set: give one (--set data.dataset_path= "
                             "clears the one-dataset form)")
        if self.num_workers < 0:
            raise ValueError(f"data.num_workers must be >= 0, got {self.num_workers}")
        self.entries()

    def entries(self) -> list[DatasetEntry]:
        """The run's datasets in order, checked, each with its name ([] when neither field is set)."""
        raw = self.datasets if self.datasets else [{"path": self.dataset_path}] if self.dataset_path else []
        entries = [DatasetEntry.parse(r, f"data.datasets[{i}]" if self.datasets else "data.dataset_path") for i, r in
                   enumerate(raw)]
        named = [e.name for e in entries if e.name]
        dup = next((n for i, n in enumerate(named) if n in named[:i]), None)
        if dup is not None:
            raise ValueError(f"data.datasets: two datasets are named {dup!r} (names must be unique)")
        taken = set(named)
        out = []
        for e in entries:
            name = e.name
            if not name:
                base = re.sub(r"[^A-Za-z0-9_.-]", "_", PurePath(e.path).name).lstrip(".-") or "dataset"
                name, k = base, 2
                while name in taken:
                    name, k = f"{base}-{k}", k + 1
                taken.add(name)
            out.append(replace(e, name=name))
        return out


@dataclass
class ActionConfig(Config):
    """How actions become model targets.

    Args:
        mode: auto | absolute | delta (per-step increments) | relative (to the current state); grippers stay absolute.
            auto: delta for datasets whose meta.json action_meaning is absolute (state-space targets), the actions
            as they are (absolute) for delta, relative and command actions; a mode that contradicts it is refused.
        norm_method: quantile (q01..q99 to -1..1) | minmax | zscore.
        clip: clip normalized values to [-clip, clip] (None: no clipping).
        pad: last (repeat the last action) | zero, for chunk steps past an episode's end.
        pad_index: the slots of the padded action vector the dataset's dims go to ([]: the first ones).
    """

    mode: str = AUTO_MODE
    norm_method: str = "quantile"
    clip: float | None = 1.0
    pad: str = "last"
    pad_index: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        _check("action.mode", self.mode, (AUTO_MODE, *ACTION_MODES))
        _check("action.norm_method", self.norm_method, NORM_METHODS)
        _check("action.pad", self.pad, PAD_MODES)


@dataclass
class AugmentConfig(Config):
    """Image augmentation of the training views (dexvla.data.augment.AugmentViews), drawn anew for every sample in
    the DataLoader workers from trainer.seed; never applied at inference. The defaults leave the views as they are.

    Args:
        crop_scale: random-resized crop: the crop's area as a fraction of the view, drawn in [min, max] with
            0 < min <= max <= 1, then resized back to the model's image size ([1, 1]: no crop).
        crop_ratio: the crop's aspect ratio (width / height) drawn log-uniformly in [min, max], 0 < min <= 1 <= max.
        brightness: multiply the view by a factor drawn in [1 - brightness, 1 + brightness], in [0, 1) (0: none).
        contrast: blend with the view's mean grey by a factor drawn in [1 - contrast, 1 + contrast], in [0, 1).
        saturation: blend with the view's greyscale by a factor drawn in [1 - saturation, 1 + saturation], in [0, 1).
        hue: rotate the hue by a fraction of a turn drawn in [-hue, hue], in [0, 0.5].
    """

    crop_scale: list[float] = field(default_factory=lambda: [1.0, 1.0])
    crop_ratio: list[float] = field(default_factory=lambda: [1.0, 1.0])
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0
    hue: float = 0.0

    def __post_init__(self) -> None:
        for name in ("crop_scale", "crop_ratio"):
            val = getattr(self, name)
            if len(val) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in val):
                raise ValueError(f"augment.{name} must hold two numbers [min, max], got {val!r}")
        lo, hi = self.crop_scale
        if not 0.0 < lo <= hi <= 1.0:
            raise ValueError(f"augment.crop_scale must satisfy 0 < min <= max <= 1, got {self.crop_scale}")
        lo, hi = self.crop_ratio
        if not 0.0 < lo <= 1.0 <= hi:
            raise ValueError(f"augment.crop_ratio must satisfy 0 < min <= 1 <= max, got {self.crop_ratio}")
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"augment.{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"augment.hue must be in [0, 0.5], got {self.hue}")

    @property
    def crops(self) -> bool:
        """Whether views are cropped (a scale or an aspect ratio other than [1, 1])."""
        return list(self.crop_scale) != [1.0, 1.0] or list(self.crop_ratio) != [1.0, 1.0]

    @property
    def active(self) -> bool:
        """Whether any augmentation changes a view."""
        return self.crops or any(getattr(self, n) > 0 for n in ("brightness", "contrast", "saturation", "hue"))


@dataclass
class TokenizerConfig(Config):
    """The prompt's tokenizer and template.

    Args:
        path: a local HF tokenizer folder ("": a tiny byte-level BPE trained on the corpus and the dataset's prompts).
        vocab_size: vocabulary of the tiny BPE (when path is "").
        max_prompt_tokens: prompt tokens kept (longer prompts are cut, with a warning).
        prompt_template: the prompt: one <image> (where the views go) and {prompt} (the instruction).
    """

    path: str = ""
    vocab_size: int = 1024
    max_prompt_tokens: int = 64
    prompt_template: str = DEFAULT_TEMPLATE


@dataclass
class InferenceConfig(Config):
    """``--task inference`` serves a checkpoint (see ``dexvla serve``); ``--task check`` runs it on dataset frames.
    Its server defaults are ``dexvla serve``'s.

    Args:
        checkpoint: the checkpoint folder ("": the newest under trainer.output_dir).
        device: auto (CUDA when there is a GPU) | cpu | cuda | cuda:N.
        seed: seed of the policy's sampling noise and of the frames --task check draws.
        num_samples: dataset frames --task check runs the policy on.
        host: address to bind (127.0.0.1: this machine only).
        port: port to bind (0: any free one).
        token: bearer token every route but /healthz requires ("": none).
        max_batch: batch up to this many concurrent requests into one model call (1: no batching).
        batch_wait_ms: milliseconds a batch waits to fill.
        openpi_map: the openpi protocol's observation keys (`dexvla serve --protocol openpi`) -> what each carries:
            a camera name of the checkpoint, "state" (several keys: concatenated in this order) or "prompt". An
            entry replaces the default naming the same key or target; the defaults: observation/image -> the first
            camera, observation/wrist_image -> the second, observation/<name> -> any further one,
            observation/state -> state, prompt -> prompt ({}: the defaults alone).
    """

    checkpoint: str = ""
    device: str = "auto"
    seed: int = 0
    num_samples: int = 16
    host: str = "127.0.0.1"
    port: int = 8000
    token: str = ""
    max_batch: int = 1
    batch_wait_ms: float = 2.0
    openpi_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_map(self.openpi_map, "inference.openpi_map")

    def openpi_keys(self, cameras: list[str], state_dim: int, base: dict[str, str] | None = None,
                    complete: bool = True) -> dict[str, str]:
        """``openpi_map`` over ``base`` (default: the protocol's default keys): openpi key -> camera | "state" |
        "prompt" (:func:`dexvla_client.openpi_keys.resolve_keys`, the one rule)."""
        return resolve_keys(self.openpi_map, cameras, state_dim, base=base, complete=complete)
