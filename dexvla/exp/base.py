"""BaseExp: one experiment = its config sections + the tasks that run it (train, inference = serve, check,
norm_stats).

    @dataclass
    class MyExp(CogACTExp):
        data: DataConfig = field(default_factory=lambda: DataConfig(dataset_path="data/pick_cube"))

    if __name__ == "__main__":
        MyExp.main()

    python my_exp.py --task train --set trainer.max_steps=2000 --set optimizer.lr=3e-5
    torchrun --nproc_per_node=4 my_exp.py --task train
    python my_exp.py --task train --resume          # continue from the newest checkpoint
    python my_exp.py --print-config

The building blocks (``build_tokenizer``, ``build_pipeline``, ``build_policy``, ``build_loader``,
``callbacks``) are methods, so an Exp changes one stage by overriding one method. The resolved config is
saved as ``exp.json`` in every checkpoint and :func:`load_exp` rebuilds the same Exp from it.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Sequence

import numpy as np
import torch

from ..data.errors import DexdataError
from ..data.stats import NORM_STATS_FILE, NormStats, compute_norm_stats
from ..data.transforms import Chunk, DeltaActions, Normalize, PadDims, Pipeline
from ..fields import Config, apply_override, from_dict, to_dict
from ..models.tokenizer import load_tokenizer, train_tiny_tokenizer
from ..policies.base import PolicyConfig, VLAPolicy, build_policy, policy_for_config
from ..policies.processor import Processor
from ..policies.types import PolicyInfo
from .config import ActionConfig, DataConfig, InferenceConfig, OptimizerConfig, TokenizerConfig, TrainerConfig

if TYPE_CHECKING:  # reading datasets needs PyAV; serving a checkpoint does not
    from ..data.reader import DexdataReader
    from ..data.torch_dataset import DexDataset

log = logging.getLogger("dexvla.exp")
EXP_FILE = "exp.json"
TASKS = ("train", "inference", "check", "norm_stats")
EXPS: dict[str, type[BaseExp]] = {}


def register_exp(cls: type[BaseExp]) -> type[BaseExp]:
    """Register a policy's base Exp under its policy name (what :func:`load_exp` falls back to)."""
    EXPS[cls.name] = cls
    return cls


@dataclass
class DatasetInfo:
    """What inference needs to know of the training data: camera names -> jsonl keys in model order,
    dims, and which action dims are grippers (kept absolute) or angles (wrapped)."""

    cameras: dict[str, str]
    state_dim: int
    action_dim: int
    non_delta_dims: list[int]
    periodic_dims: list[int]
    periodic_range: float
    action_meaning: str = "absolute"  # how the dataset's actions read: absolute, delta (per step), relative
    controller: str = ""  # the controller that consumes them (twin datasets record it), e.g. "ee_abs"
    robot: str = ""
    camera_sizes: dict[str, list[int]] = field(default_factory=dict)  # camera name -> [height, width] recorded

    @classmethod
    def of(cls, reader: DexdataReader, image_keys: list[str]) -> DatasetInfo:
        meta = reader.meta
        names = {c.key: c.name for c in meta.cameras}
        table = reader.table(0)
        return cls(cameras={names[k]: k for k in image_keys}, state_dim=int(table.state.shape[1]),
                   action_dim=int(table.action.shape[1]), non_delta_dims=list(meta.non_delta_dims),
                   periodic_dims=list(meta.periodic_dims), periodic_range=float(meta.periodic_range),
                   action_meaning=str(meta.extra.get("action_meaning", "absolute")),
                   controller=str(meta.extra.get("collect", {}).get("controller", "")), robot=meta.robot or "",
                   camera_sizes={c.name: [c.height, c.width] for c in meta.cameras if c.key in image_keys})

    def policy_info(self, policy: str, model: str, horizon: int, image_size: int, stateful: bool = False) -> PolicyInfo:
        """What a server announces of a policy trained on this data (``GET /v1/info``)."""
        return PolicyInfo(policy=policy, model=model, action_dim=self.action_dim, state_dim=self.state_dim,
                          horizon=horizon, meaning=self.action_meaning, gripper_dims=list(self.non_delta_dims),
                          cameras=list(self.cameras), image_size=[image_size, image_size], controller=self.controller,
                          robot=self.robot, stateful=stateful, camera_sizes=dict(self.camera_sizes))


@dataclass
class BaseExp(Config):
    """The sections every experiment has; a policy's Exp sets ``model`` to its policy config."""

    name: ClassVar[str] = "base"
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    data: DataConfig = field(default_factory=DataConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    model: PolicyConfig = field(default_factory=PolicyConfig)

    # ------------------------------------------------------------ paths and data
    @property
    def output_dir(self) -> Path:
        return Path(self.trainer.output_dir or f"runs/{type(self).__name__}")

    def open_dataset(self) -> DexdataReader:
        if not self.data.dataset_path:
            raise ValueError("data.dataset_path is empty: point it at a Dexdata folder "
                             "(--set data.dataset_path=DIR; `dostwins collect` or `dexvla data generate` make one)")
        from ..data.reader import DexdataReader

        return DexdataReader(self.data.dataset_path)

    def image_keys(self, reader: DexdataReader) -> list[str]:
        """The jsonl keys of the cameras the model reads, in order."""
        names = self.data.image_keys or [c.key for c in reader.meta.cameras]
        return [reader.meta.camera(n).key for n in names]

    def norm_stats(self, reader: DexdataReader | None = None) -> NormStats:
        """The statistics for this Exp's action mode and horizon: the dataset's own norm_stats.json when
        it describes the same thing, else those in output_dir (computed there when missing)."""
        reader = reader or self.open_dataset()
        for path in (reader.root / NORM_STATS_FILE, self.output_dir / NORM_STATS_FILE):
            if path.exists():
                stats = NormStats.load(path)
                if stats.action_mode == self.action.mode and stats.horizon == self.model.horizon:
                    return stats
        return self.run_norm_stats(reader)

    def run_norm_stats(self, reader: DexdataReader | None = None) -> NormStats:
        """``--task norm_stats``: compute and write ``output_dir/norm_stats.json``."""
        reader = reader or self.open_dataset()
        stats = compute_norm_stats(reader, action_mode=self.action.mode, horizon=self.model.horizon,
                                   method=self.action.norm_method, progress=self.trainer.progress)
        self.output_dir.mkdir(parents=True, exist_ok=True)
        stats.save(self.output_dir / NORM_STATS_FILE)
        return stats

    # ------------------------------------------------------------ building blocks
    def build_tokenizer(self, reader: DexdataReader | None = None) -> Any:
        """The tokenizer with this policy's special tokens."""
        if self.tokenizer.path:
            tok = load_tokenizer(self.tokenizer.path)
        else:
            prompts: set[str] = set()
            if reader is not None:
                for ep in range(min(reader.num_episodes, 200)):
                    prompts.update(reader.table(ep).prompts)
            tok = train_tiny_tokenizer(sorted(prompts), vocab_size=self.tokenizer.vocab_size)
        return policy_for_config(self.model).prepare_tokenizer(tok, self.model)

    def build_pipeline(self, stats: NormStats, info: DatasetInfo) -> Pipeline:
        """Chunk -> DeltaActions -> Normalize -> PadDims (the stages shared by training and inference)."""
        if stats.action_mode != self.action.mode or stats.horizon != self.model.horizon:
            raise DexdataError(NORM_STATS_FILE, f"describes {stats.action_mode} actions over {stats.horizon} steps, "
                                                f"the Exp trains {self.action.mode} over {self.model.horizon}")
        if info.state_dim and "state" not in stats.stats:
            raise DexdataError(NORM_STATS_FILE, f"has no 'state' statistics, and the dataset's state has "
                                                f"{info.state_dim} dims (the model would see it unnormalized): rerun "
                                                "`dexvla data stats` (or --task norm_stats)")
        return Pipeline([
            Chunk(self.model.horizon, pad=self.action.pad),
            DeltaActions(self.action.mode, info.non_delta_dims, info.periodic_dims, info.periodic_range),
            Normalize(stats.stats, self.action.norm_method, clip=self.action.clip,
                      keys=("state", "actions") if info.state_dim else ("actions",)),
            PadDims(self.model.action_dim, self.action.pad_index or None),
        ])

    def build_policy(self, tokenizer: Any, arch: dict | None = None) -> VLAPolicy:
        return build_policy(self.model, tokenizer, arch=arch)

    def build_processor(self, tokenizer: Any, policy: VLAPolicy, image_keys: list[str]) -> Processor:
        return Processor(tokenizer, image_keys, policy.vlm.tokens_per_image, self.model.vlm.image_size,
                         template=self.tokenizer.prompt_template, max_prompt_tokens=self.tokenizer.max_prompt_tokens)

    def build_dataset(self, reader: DexdataReader, pipeline: Pipeline, processor: Processor,
                      info: DatasetInfo) -> DexDataset:
        """The training samples: the model's views decoded at their recorded size, then the data transforms and
        the processor, which resizes the views to the model's input exactly as it does for a served observation."""
        from ..data.torch_dataset import DexDataset

        return DexDataset(reader, Pipeline(list(pipeline.stages) + [processor]), image_keys=list(info.cameras.values()))

    def build_sampler(self, reader: DexdataReader, info: Any) -> Any:
        from ..train.dist import ShardedSampler

        return ShardedSampler(len(reader), info, seed=self.trainer.seed, shuffle=True, drop_last=True)

    def build_loader(self, dataset: DexDataset, sampler: Any, processor: Processor) -> torch.utils.data.DataLoader:
        kw: dict[str, Any] = {}
        if self.data.num_workers > 0:
            kw = {"persistent_workers": True, "prefetch_factor": 4, "multiprocessing_context": "spawn"}
        g = torch.Generator().manual_seed(self.trainer.seed)
        return torch.utils.data.DataLoader(dataset, batch_size=self.trainer.batch_size, sampler=sampler,
                                           num_workers=self.data.num_workers, collate_fn=processor.collate,
                                           drop_last=True, generator=g, **kw)

    def callbacks(self) -> list[Any]:
        """Run on every checkpoint during training (e.g. a twin evaluation); none by default."""
        return []

    # ------------------------------------------------------------ serialization
    def to_json(self, dataset: DatasetInfo | None = None) -> dict[str, Any]:
        out = {"exp": f"{type(self).__module__}:{type(self).__qualname__}",
               "policy": policy_for_config(self.model).name, "config": to_dict(self),
               "exp_overrides": exp_overrides(type(self))}
        if dataset is not None:
            out["dataset"] = to_dict(dataset)
        return out

    # ------------------------------------------------------------ tasks
    def train(self, resume: bool = False) -> Path:
        """Train; returns the final checkpoint folder."""
        from ..train.run import run_training

        return run_training(self, resume=resume)

    def load_policy(self) -> Any:
        """The runtime Policy of ``inference.checkpoint`` (default: the newest checkpoint of this Exp)."""
        from ..policies.runtime import Policy
        from ..train.checkpoint import latest_checkpoint

        folder = Path(self.inference.checkpoint) if self.inference.checkpoint else latest_checkpoint(self.output_dir)
        if folder is None:
            raise FileNotFoundError(f"{self.output_dir}: no checkpoint (train first or set inference.checkpoint)")
        return Policy.from_checkpoint(folder, device=self.inference.device, seed=self.inference.seed), folder

    def build_server(self) -> Any:
        """The inference server of ``--task inference`` (not started)."""
        from ..serve.server import PolicyServer, ServeConfig

        inf = self.inference
        policy, _ = self.load_policy()
        return PolicyServer(policy, ServeConfig(host=inf.host, port=inf.port, token=inf.token,
                                                max_batch=inf.max_batch, batch_wait_ms=inf.batch_wait_ms))

    def run_inference(self) -> None:
        """``--task inference``: serve the checkpoint until interrupted."""
        server = self.build_server()
        print(f"serving {server.info.policy} on {server.url}", flush=True)
        server.serve_forever()

    def run_check(self) -> dict[str, float]:
        """``--task check``: run the checkpoint on dataset frames: mean absolute error of the first action
        against the recorded one, and the latency per chunk."""
        from ..policies.runtime import Observation

        policy, folder = self.load_policy()
        reader = self.open_dataset()
        rng = np.random.default_rng(self.inference.seed)
        picks = rng.choice(len(reader), size=min(self.inference.num_samples, len(reader)), replace=False)
        errs, times = [], []
        for index in picks:
            ep, t = reader.locate(int(index))
            s = reader.sample(ep, t, image_keys=list(policy.cameras.values()))
            policy.reset()
            t0 = time.perf_counter()
            chunk = policy.act(Observation(images=s["images"], state=s["state"], prompt=s["prompt"]))
            times.append(time.perf_counter() - t0)
            errs.append(float(np.abs(chunk.actions[0] - s["actions"][0]).mean()))
        result = {"checkpoint": str(folder), "samples": len(picks), "first_action_mae": float(np.mean(errs)),
                  "latency_ms": 1000 * float(np.median(times))}
        print(json.dumps(result, indent=2))
        return result

    # ------------------------------------------------------------ command line
    @classmethod
    def main(cls, argv: Sequence[str] | None = None) -> int:
        """``--task train|inference|norm_stats``, ``--set a.b=value`` (repeatable), ``--print-config``,
        ``--resume``."""
        parser = argparse.ArgumentParser(
            prog=Path(sys.argv[0]).name, description=f"{cls.__name__}: {(cls.__doc__ or '').strip().splitlines()[0]}"
            if cls.__doc__ else cls.__name__)
        parser.add_argument("--task", choices=TASKS, default="train", help="what to run (default: train)")
        parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                            help="override a config field, e.g. --set trainer.max_steps=500 (repeatable)")
        parser.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
        parser.add_argument("--resume", action="store_true", help="train: continue from the newest checkpoint")
        args = parser.parse_args(argv)
        logging.basicConfig(level=logging.INFO, format="%(message)s")
        try:
            exp = cls()
            for assignment in args.overrides:
                apply_override(exp, assignment)
        except ValueError as e:
            parser.error(str(e))
        if args.print_config:
            print(json.dumps(exp.to_json(), indent=2))
            return 0
        if args.task == "train":
            exp.train(resume=args.resume)
        elif args.task == "inference":
            exp.run_inference()
        elif args.task == "check":
            exp.run_check()
        else:
            path = exp.output_dir / NORM_STATS_FILE
            exp.run_norm_stats()
            print(f"wrote {path}")
        return 0


def exp_overrides(cls: type[BaseExp]) -> list[str]:
    """The methods ``cls`` defines beyond the registered Exp of its policy (or :class:`BaseExp`): what would be
    lost if the checkpoint's Exp were rebuilt as that Exp (saved in exp.json, checked by :func:`load_exp`)."""
    from . import policies  # noqa: F401  (registers the policy Exps)

    bases = set(EXPS.values()) | {BaseExp}
    names = set()
    for c in cls.__mro__:
        if c in bases or c is object:
            break
        for name, value in vars(c).items():
            if isinstance(value, (staticmethod, classmethod, property)) or callable(value):
                if not (name.startswith("__") and name.endswith("__")) and not isinstance(value, type):
                    names.add(name)
    return sorted(names)


INFERENCE_METHODS = ("build_pipeline", "build_processor")  # the Exp methods a checkpoint's policy is rebuilt with


def _resolve_exp(spec: str, import_modules: bool) -> type[BaseExp] | None:
    """The class ``module:qualname`` names, if its module is loaded (``__main__``: the running script) or, with
    ``import_modules``, importable."""
    module, _, qualname = spec.partition(":")
    if not module:
        return None
    try:
        if module == "__main__" or not import_modules:
            obj: Any = sys.modules[module]
        else:
            obj = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError, KeyError):
        return None
    return obj if isinstance(obj, type) and issubclass(obj, BaseExp) else None


def load_exp(folder: str | Path, import_modules: bool = True) -> tuple[BaseExp, dict[str, Any]]:
    """The Exp saved in a checkpoint folder's exp.json and the file's other sections (``dataset``).

    Its own class when importable (a class of the running script counts; with ``import_modules`` False, as for a
    checkpoint that is not trusted, only modules already loaded are looked in: nothing the checkpoint names is
    imported); else the registered Exp of its policy, which is exact when the class changed only config defaults
    or methods serving does not call. A class whose overrides of :data:`INFERENCE_METHODS` (from exp.json's
    ``exp_overrides``) would be lost that way is refused with a one-line error saying how to make it importable; a
    checkpoint that predates the record is rebuilt with a warning."""
    from . import policies  # noqa: F401  (registers the policy Exps)

    path = Path(folder) / EXP_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing (not a dexvla checkpoint?)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("config"), dict):
        raise ValueError(f"{path}: expected an object with a 'config' object")
    spec = str(data.get("exp", ""))
    cls = _resolve_exp(spec, import_modules)
    if cls is None:
        policy = data.get("policy")
        if policy not in EXPS:
            raise ValueError(f"{path}: unknown policy {policy!r} (known: {', '.join(sorted(EXPS))})")
        cls = EXPS[policy]
        lost = data.get("exp_overrides")
        if lost is not None:
            lost = [m for m in lost if m in INFERENCE_METHODS]
        if lost:
            raise ValueError(f"{path}: its Exp {spec} overrides {', '.join(lost)}, which cannot be loaded here "
                             f"(its module is not importable{': it ran as a script' if spec.startswith('__main__') else ''}"
                             f"); move the class into an importable module (on PYTHONPATH) and train again, or "
                             f"serve it from its own script (--task inference)")
        if lost is None and spec and spec != f"{cls.__module__}:{cls.__qualname__}":
            log.warning("%s: its Exp %s is not importable here; rebuilt as %s.%s, without any methods it overrode "
                        "(checkpoint saved before exp_overrides were recorded)", path, spec, cls.__module__,
                        cls.__qualname__)
    return from_dict(cls, data["config"], where=str(path)), data
