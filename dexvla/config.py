"""The experiment's config sections (``trainer``, ``optimizer``, ``data``, ``action``, ``tokenizer``,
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

from dataclasses import dataclass, field

# how actions become model targets (data.transforms.DeltaActions): the light client's words, defined there once (it
# integrates served chunks with them)
from dexvla_client.actions import ACTION_MODES
from dexvla_client.openpi_keys import check_map, resolve_keys

from .fields import Config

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
        ema_decay: EMA of the weights per step, in [0, 1) (0: none; else the checkpoint's weights are the EMA's).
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


@dataclass
class DataConfig(Config):
    """The Dexdata dataset to train on.

    Args:
        dataset_path: the Dexdata folder (`dostwins collect` or `dexvla data generate` make one).
        image_keys: camera names or jsonl keys the model reads, in model order ([]: every camera of the dataset).
        num_workers: DataLoader worker processes decoding samples (0: in the training process).
    """

    dataset_path: str = ""
    image_keys: list[str] = field(default_factory=list)
    num_workers: int = 2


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
