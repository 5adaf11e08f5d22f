"""The experiment's config sections (the policy's own section is its ``<Name>Config`` in dexvla.policies).

Every field here is read somewhere (tests/dexvla/exp/test_fields_used.py proves it); each default lives
here once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..data.transforms import ACTION_MODES, NORM_METHODS, PAD_MODES
from ..fields import Config
from ..policies.processor import DEFAULT_TEMPLATE
from ..serve.server import ServeConfig

_SERVE = ServeConfig()  # the server's defaults are the inference section's

PRECISIONS = ("auto", "fp32", "bf16")
STRATEGIES = ("ddp", "fsdp")
SCHEDULES = ("cosine", "linear", "constant")
COMPILE_MODES = ("auto", "blocks", "none")


def _check(name: str, value: object, allowed: tuple) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


@dataclass
class TrainerConfig(Config):
    """The training loop. ``batch_size`` is per process; the global batch is batch_size x grad_accum x
    processes. ``output_dir`` "" means ``runs/<exp name>``."""

    output_dir: str = ""
    max_steps: int = 10_000
    batch_size: int = 8
    grad_accum: int = 1
    max_grad_norm: float = 1.0  # 0: no clipping
    log_every: int = 10
    save_every: int = 1_000
    save_total_limit: int = 2  # 0: keep every checkpoint
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    precision: str = "auto"  # auto (bf16 autocast on GPU, fp32 on CPU) | fp32 | bf16
    strategy: str = "ddp"  # ddp | fsdp (shards each LLM/vision/expert layer; for models that do not fit a GPU)
    compile: str = "auto"  # auto (blocks on CUDA unless FSDP; none on the CPU) | blocks (compile each layer) | none
    ema_decay: float = 0.0  # 0: no EMA; else the EMA weights are what the checkpoint's model.safetensors holds
    tensorboard: bool = True  # also log to TensorBoard when it is installed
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
    """AdamW with linear warmup then a cosine (or linear / constant) schedule down to
    ``lr * min_lr_ratio``. A module's ``*_lr`` (None: ``lr``) sets its group's peak rate."""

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
    """The Dexdata dataset to train on. ``image_keys``: camera names or jsonl keys, in model order
    ([]: every camera of the dataset)."""

    dataset_path: str = ""
    image_keys: list[str] = field(default_factory=list)
    num_workers: int = 2


@dataclass
class ActionConfig(Config):
    """How actions become model targets: ``mode`` (absolute | delta | relative to the state), the
    normalization ``norm_method`` (quantile maps q01..q99 to -1..1), ``clip`` on normalized values
    (None: none), ``pad`` for chunks that run past an episode's end, and ``pad_index``: the slots of the
    padded action vector the dataset's dims go to ([]: the first ones)."""

    mode: str = "delta"
    norm_method: str = "quantile"
    clip: float | None = 1.0
    pad: str = "last"
    pad_index: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        _check("action.mode", self.mode, ACTION_MODES)
        _check("action.norm_method", self.norm_method, NORM_METHODS)
        _check("action.pad", self.pad, PAD_MODES)


@dataclass
class TokenizerConfig(Config):
    """``path``: a local HF tokenizer folder; "" trains a tiny byte-level BPE (``vocab_size``) on the
    embedded corpus and the dataset's prompts. The prompt template holds one ``<image>`` and ``{prompt}``."""

    path: str = ""
    vocab_size: int = 1024
    max_prompt_tokens: int = 64
    prompt_template: str = DEFAULT_TEMPLATE


@dataclass
class InferenceConfig(Config):
    """``--task inference`` serves a checkpoint ("" = the newest under trainer.output_dir) on ``host:port``
    (see ``dexvla serve``); ``--task check`` runs it on ``num_samples`` dataset frames instead."""

    checkpoint: str = ""
    device: str = "auto"
    seed: int = 0
    num_samples: int = 16
    host: str = _SERVE.host
    port: int = _SERVE.port
    token: str = _SERVE.token  # bearer token clients must send ("" = none)
    max_batch: int = _SERVE.max_batch  # >1: dynamic batching of concurrent requests
    batch_wait_ms: float = _SERVE.batch_wait_ms
