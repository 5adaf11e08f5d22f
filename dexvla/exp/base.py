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
saved in every checkpoint (the model section in ``config.json``, the others in ``exp.json``:
:mod:`dexvla.policies.checkpoint`) and :func:`dexvla.exp.load.load_exp` rebuilds the same Exp from it.
``--print-config`` and ``--help`` list every field with its value and its line of its section's ``Args:``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Sequence

import numpy as np
import torch

from ..checkpoint_files import EXP_FILE, CheckpointError, latest_checkpoint  # noqa: F401  (EXP_FILE: re-exported)
from ..config import (ActionConfig, AugmentConfig, ConfigError, DataConfig, DatasetEntry, InferenceConfig,
                      OptimizerConfig, TokenizerConfig, TrainerConfig)
from ..data.augment import AugmentViews
from ..data.errors import DexdataError
from ..data.meaning import DESCRIPTIONS, resolve_action_mode
from ..data.layout import dataset_slots, describe_slots
from ..data.meta import META_FILE
from ..data.mixture import DatasetMix, WeightedSampler
from ..data.stats import NORM_STATS_FILE, NormStats, compute_norm_stats, stats_file
from ..data.transforms import Pipeline
from ..fields import Config, apply_override, doc_summary, format_fields, to_dict
from ..models.tokenizer import load_tokenizer, train_tiny_tokenizer
from ..policies.base import PolicyConfig, VLAPolicy
from ..policies.checkpoint import checkpoint_json
from ..policies.processor import Processor
from ..policies.recipe import build_pipeline, build_processor
from ..policies.registry import build_policy, policy_for_config
from ..policies.runtime import Policy
from ..policies.types import DatasetInfo, Observation  # (DatasetInfo: re-exported)
from ..serve.server import PolicyServer, ServeConfig
from ..train.dist import ShardedSampler
from ..progress import on_terminal
from .run import run_training

if TYPE_CHECKING:  # reading datasets needs PyAV; serving a checkpoint does not
    from ..data.reader import DexdataReader
    from ..data.torch_dataset import DexDataset

log = logging.getLogger("dexvla.exp")
TASKS = ("train", "inference", "check", "norm_stats")
EXPS: dict[str, type[BaseExp]] = {}


def register_exp(cls: type[BaseExp]) -> type[BaseExp]:
    """Register a policy's base Exp under its policy name (what :func:`load_exp` falls back to)."""
    EXPS[cls.name] = cls
    return cls


@dataclass
class BaseExp(Config):
    """The sections every experiment has; a policy's Exp sets ``model`` to its policy config.

    Args:
        trainer: the training loop (dexvla.config.TrainerConfig).
        optimizer: AdamW and its schedule (dexvla.config.OptimizerConfig).
        data: the dataset (dexvla.config.DataConfig).
        action: how actions become model targets (dexvla.config.ActionConfig).
        augment: image augmentation of the training views, never at inference (dexvla.config.AugmentConfig).
        tokenizer: the prompt's tokenizer and template (dexvla.config.TokenizerConfig).
        inference: serving and checking a checkpoint (dexvla.config.InferenceConfig).
        model: the policy's own config (its <Name>Config in dexvla.policies).
    """

    name: ClassVar[str] = "base"
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    data: DataConfig = field(default_factory=DataConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    model: PolicyConfig = field(default_factory=PolicyConfig)

    # ------------------------------------------------------------ paths and data
    @property
    def output_dir(self) -> Path:
        return Path(self.trainer.output_dir or f"runs/{type(self).__name__}")

    def _entries(self) -> list[DatasetEntry]:
        entries = self.data.entries()
        if not entries:
            raise ValueError("data.dataset_path is empty: point it at a Dexdata folder "
                             "(--set data.dataset_path=DIR; `dostwins collect` or `dexvla data generate` make one), "
                             "or list several in data.datasets")
        return entries

    def open_dataset(self, index: int = 0) -> DexdataReader:
        """The Exp's dataset (``index``: the one of ``data.datasets``; the first by default). For one dataset
        ``action.mode="auto"`` becomes here the mode its ``action_meaning`` calls for (saved so in the checkpoints'
        exp.json); a mode that contradicts it is refused."""
        entries = self._entries()
        from ..data.reader import DexdataReader  # PyAV: only where a dataset is read (serving reads none)

        reader = DexdataReader(entries[index].path)
        if len(entries) == 1:
            self._settle_mode([reader])
        else:
            self.action_mode(reader)  # refused here when it contradicts the dataset
        return reader

    def open_datasets(self) -> list[DexdataReader]:
        """Every dataset of the run, in ``data.datasets`` order. ``action.mode="auto"`` becomes the mode their
        ``action_meaning`` calls for when it is the same for all; else it stays ``auto`` and each dataset's
        pipeline and stats take its own (:meth:`action_mode`)."""
        from ..data.reader import DexdataReader  # PyAV: only where a dataset is read (serving reads none)

        readers = [DexdataReader(e.path) for e in self._entries()]
        self._settle_mode(readers)
        return readers

    def action_mode(self, reader: DexdataReader) -> str:
        """The action mode of ``reader``'s samples: ``action.mode``, ``auto`` resolved by its action meaning."""
        return resolve_action_mode(self.action.mode, reader.meta.action_meaning, reader.root / META_FILE)

    def _settle_mode(self, readers: list[DexdataReader]) -> None:
        modes = [self.action_mode(r) for r in readers]
        if len(set(modes)) == 1 and modes[0] != self.action.mode:
            for r in readers:
                meaning = r.meta.action_meaning
                log.info("action.mode auto -> %s: %s declares its actions %s (%s)", modes[0], r.root / META_FILE,
                         meaning, DESCRIPTIONS[meaning])
            self.action.mode = modes[0]
        elif len(set(modes)) > 1:
            log.info("action.mode auto, per dataset: %s", ", ".join(f"{r.root} {m}" for r, m in zip(readers, modes)))

    def image_keys(self, reader: DexdataReader, index: int = 0) -> list[str]:
        """The jsonl keys of the cameras the model reads from dataset ``index`` (``reader``), in order: its
        ``data.datasets`` entry's ``image_keys``, else ``data.image_keys`` (camera names or ``images_N`` keys), else
        every camera."""
        entries = self.data.entries()
        own = list(entries[index].image_keys) if index < len(entries) else []
        names = own or self.data.image_keys or [c.key for c in reader.meta.cameras]
        field_name = f"data.datasets[{index}].image_keys" if own else "data.image_keys"
        known = [c.key for c in reader.meta.cameras] + [c.name for c in reader.meta.cameras]
        missing = [n for n in names if n not in known]
        if missing:
            raise DexdataError(reader.root / META_FILE, f"no camera {missing[0]!r} ({field_name} names it); its "
                                                        f"cameras are {[c.name for c in reader.meta.cameras]}")
        return [reader.meta.camera(n).key for n in names]

    def arm_layout(self, reader: DexdataReader, index: int = 0) -> tuple[list[int], list[int]]:
        """(action slots, state slots) of dataset ``index`` in the model's ``model.action_dim``-wide vectors: its
        entry's ``pad_index`` / ``state_index``, else ``action.pad_index``, else its arm layout from meta.json
        (:mod:`dexvla.data.layout`: one arm from slot 0, two arms one per half)."""
        entries = self.data.entries()
        entry = entries[index] if index < len(entries) else None
        meta, table = reader.meta, reader.table(0)
        a_dim, s_dim = int(table.action.shape[1]), int(table.state.shape[1])
        width = self.model.action_dim
        own = entry is not None and bool(entry.pad_index)
        where = f"data.datasets[{index}]" if self.data.datasets else "action"
        explicit = list(entry.pad_index if own else self.action.pad_index)
        try:
            action = explicit or dataset_slots(a_dim, width, meta.action_names or (), meta.non_delta_dims)
            if entry and entry.state_index:
                state = list(entry.state_index)
            elif explicit and s_dim == a_dim:
                state = explicit
            else:
                state = dataset_slots(s_dim, width, meta.state_names or (),
                                      meta.non_delta_dims if s_dim == a_dim else ())
        except DexdataError as e:
            raise DexdataError(reader.root / META_FILE, f"{e.message}: set {where}.pad_index") from None
        for slots, dim, name in ((action, a_dim, f"{where if own else 'action'}.pad_index"),
                                 (state, s_dim, f"data.datasets[{index}].state_index")):
            if len(slots) != dim or max(slots, default=-1) >= width:
                raise DexdataError(reader.root / META_FILE, f"{name} {slots} does not place its {dim} dims in the "
                                                            f"model's {width} slots (model.action_dim)")
        return action, state

    def dataset_info(self, reader: DexdataReader, index: int = 0, several: bool = False) -> DatasetInfo:
        """What a checkpoint records of dataset ``index``: :meth:`DatasetInfo.of` its cameras, with its name and arm
        layout (:meth:`arm_layout`), and with ``several`` (a run of several datasets) its prompts."""
        entries = self._entries()
        action, state = self.arm_layout(reader, index)
        info = replace(DatasetInfo.of(reader, self.image_keys(reader, index)), name=entries[index].name,
                       action_index=action, state_index=state, prompts=reader.prompts() if several else [])
        log.info("dataset %s (%s, robot %s): actions in slots %s, state in slots %s of %d", info.name, reader.root,
                 info.robot or "unknown", describe_slots(action), describe_slots(state), self.model.action_dim)
        return info

    def stats_files(self) -> list[str]:
        """The norm stats file of each dataset, in output_dir and in checkpoints (:func:`stats_file`)."""
        return [stats_file(i, e.name) for i, e in enumerate(self._entries())]

    def norm_stats(self, reader: DexdataReader | None = None, index: int = 0) -> NormStats:
        """The statistics of dataset ``index`` (``reader``) for this Exp's action mode and horizon: the dataset's own
        norm_stats.json when it describes the same thing, else those in output_dir (its :meth:`stats_files` entry),
        else computed there; which one and why is logged."""
        reader = reader or self.open_dataset(index)
        mode = self.action_mode(reader)
        mine = self.output_dir / self.stats_files()[index]
        want = f"{mode} actions over {self.model.horizon} steps"
        skipped = []
        for path in (reader.root / NORM_STATS_FILE, mine):
            if path.exists():
                stats = NormStats.load(path)
                source = (stats.source or {}).get("dataset")
                if path == mine and source and Path(source).resolve() != reader.root.resolve():
                    skipped.append(f"{path} describes {source}")
                elif stats.action_mode == mode and stats.horizon == self.model.horizon:
                    log.info("norm stats: %s (%s, as this Exp trains)", path, want)
                    return stats
                else:
                    skipped.append(f"{path} describes {stats.action_mode} actions over {stats.horizon} steps")
        why = "; ".join(skipped) if skipped else f"{reader.root / NORM_STATS_FILE} does not exist"
        log.info("norm stats: computing %s into %s (%s; `dexvla data stats %s --action-mode %s --horizon %d` "
                 "writes them beside the dataset)", want, mine, why, reader.root, mode, self.model.horizon)
        return self.run_norm_stats(reader, index)

    def run_norm_stats(self, reader: DexdataReader | None = None, index: int = 0) -> NormStats:
        """Compute and write the stats of dataset ``index`` (``reader``) into output_dir (``norm_stats.json`` for
        the first)."""
        reader = reader or self.open_dataset(index)
        stats = compute_norm_stats(reader, action_mode=self.action_mode(reader), horizon=self.model.horizon,
                                   method=self.action.norm_method, progress=self.trainer.progress and on_terminal())
        self.output_dir.mkdir(parents=True, exist_ok=True)
        stats.save(self.output_dir / self.stats_files()[index])
        return stats

    def write_norm_stats(self) -> list[Path]:
        """``--task norm_stats``: compute and write every dataset's stats into output_dir; their paths."""
        paths = []
        for i, reader in enumerate(self.open_datasets()):
            try:
                self.run_norm_stats(reader, i)
            finally:
                reader.close()
            paths.append(self.output_dir / self.stats_files()[i])
        return paths

    # ------------------------------------------------------------ building blocks
    def build_tokenizer(self, reader: DexdataReader | Sequence[DexdataReader] | None = None) -> Any:
        """The tokenizer with this policy's special tokens (the tiny BPE: trained on the prompts of ``reader``, or
        of every reader given)."""
        if self.tokenizer.path:
            tok = load_tokenizer(self.tokenizer.path)
        else:
            readers = [] if reader is None else list(reader) if isinstance(reader, Sequence) else [reader]
            prompts = sorted({p for r in readers for p in r.prompts()})
            tok = train_tiny_tokenizer(prompts, vocab_size=self.tokenizer.vocab_size)
        return policy_for_config(self.model).prepare_tokenizer(tok, self.model)

    def build_pipeline(self, stats: NormStats, info: DatasetInfo) -> Pipeline:
        """Chunk -> DeltaActions -> Normalize -> PadDims (the stages shared by training and inference)."""
        return build_pipeline(self.action, self.model, stats, info)

    def build_policy(self, tokenizer: Any, arch: dict | None = None) -> VLAPolicy:
        return build_policy(self.model, tokenizer, arch=arch)

    def build_processor(self, tokenizer: Any, policy: VLAPolicy, image_keys: list[str]) -> Processor:
        return build_processor(self.tokenizer, self.model, tokenizer, policy, image_keys)

    def build_dataset(self, reader: DexdataReader, pipeline: Pipeline, processor: Processor,
                      info: DatasetInfo) -> DexDataset:
        """The training samples: the model's views decoded at their recorded size, then the data transforms and
        the processor, which resizes the views to the model's input exactly as it does for a served observation,
        then (training only) the ``augment`` section's :class:`~dexvla.data.augment.AugmentViews` when it changes
        anything."""
        from ..data.torch_dataset import DexDataset  # PyAV (through the reader): only where a dataset is read

        stages = [*pipeline.stages, processor]
        if self.augment.active:
            stages.append(AugmentViews(self.augment, seed=self.trainer.seed))
        return DexDataset(reader, Pipeline(stages), image_keys=list(info.cameras.values()))

    def build_sampler(self, reader: DexdataReader | DatasetMix, info: Any) -> Any:
        """The training order: a shuffled pass over the frames of one dataset, sharded over the processes; over a
        :class:`~dexvla.data.mixture.DatasetMix` of several, draws by their weights (``WeightedSampler``)."""
        if isinstance(reader, DatasetMix):
            rank, world = (info.rank, info.world_size) if info is not None else (0, 1)
            return WeightedSampler(reader.sizes, reader.weights, seed=self.trainer.seed, rank=rank, world_size=world)
        return ShardedSampler(len(reader), info, seed=self.trainer.seed, shuffle=True, drop_last=True)

    def build_loader(self, dataset: DexDataset, sampler: Any, processor: Processor) -> torch.utils.data.DataLoader:
        """The training loader: :func:`~dexvla.data.torch_dataset.make_loader` with the sharded sampler, the
        processor's collate and spawned workers."""
        from ..data.torch_dataset import make_loader  # PyAV comes with it: not needed to serve a checkpoint

        return make_loader(dataset, self.trainer.batch_size, num_workers=self.data.num_workers,
                           seed=self.trainer.seed, sampler=sampler, collate_fn=processor.collate, spawn=True)

    def callbacks(self) -> list[Any]:
        """Run on every checkpoint during training (e.g. a twin evaluation); none by default."""
        return []

    # ------------------------------------------------------------ serialization
    @classmethod
    def spec(cls) -> str:
        """``module:qualname``: what a checkpoint records of the Exp that trained it."""
        return f"{cls.__module__}:{cls.__qualname__}"

    def checkpoint_json(self, dataset: DatasetInfo, architecture: dict | None,
                        datasets: list[DatasetInfo] | None = None) -> tuple[dict, dict]:
        """(exp.json, config.json) of a checkpoint of this Exp: the model config in config.json only; ``datasets``:
        every dataset of a run of several (the first is ``dataset``)."""
        return checkpoint_json(self.spec(), exp_overrides(type(self)), to_dict(self),
                               policy_for_config(self.model).name, architecture, dataset, datasets)

    # ------------------------------------------------------------ tasks
    def train(self, resume: bool = False) -> Path:
        """Train; returns the final checkpoint folder."""
        return run_training(self, resume=resume)

    def load_policy(self) -> tuple[Policy, Path]:
        """The runtime Policy of ``inference.checkpoint`` (default: the newest checkpoint of this Exp), and its
        folder."""
        folder = Path(self.inference.checkpoint) if self.inference.checkpoint else latest_checkpoint(self.output_dir)
        if folder is None:
            raise FileNotFoundError(f"{self.output_dir}: no checkpoint (train first or set inference.checkpoint)")
        return Policy.from_checkpoint(folder, device=self.inference.device, seed=self.inference.seed), folder

    def build_server(self) -> PolicyServer:
        """The inference server of ``--task inference`` (not started)."""
        inf = self.inference
        policy, _ = self.load_policy()
        return PolicyServer(policy, ServeConfig(host=inf.host, port=inf.port, token=inf.token,
                                                max_batch=inf.max_batch, batch_wait_ms=inf.batch_wait_ms))

    def run_inference(self) -> None:
        """``--task inference``: serve the checkpoint until interrupted."""
        server = self.build_server()
        print(server.serving_line, flush=True)
        server.serve_forever()

    def run_check(self) -> dict[str, float]:
        """``--task check``: run the checkpoint on dataset frames: mean absolute error of the first action
        against the recorded one, and the latency per chunk."""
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
        """``--task train|inference|check|norm_stats``, ``--set a.b=value`` (repeatable), ``--print-config``,
        ``--resume``."""
        parser = argparse.ArgumentParser(
            prog=Path(sys.argv[0]).name, description=f"{cls.__name__}: {doc_summary(cls)}",
            formatter_class=argparse.RawDescriptionHelpFormatter,
            epilog="config fields (PATH = default  # what it is; --set PATH=VALUE changes one):\n"
                   f"{format_fields(cls())}")
        parser.add_argument("--task", choices=TASKS, default="train", help="what to run (default: train)")
        parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                            help="override a config field, e.g. --set trainer.max_steps=500 (repeatable)")
        parser.add_argument("--print-config", action="store_true",
                            help="print every config field with its resolved value and what it is, and exit")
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
            print(f"# {cls.spec()} (policy {policy_for_config(exp.model).name}); --set PATH=VALUE changes a field")
            print(format_fields(exp))
            return 0
        try:
            if args.task == "train":
                exp.train(resume=args.resume)
            elif args.task == "inference":
                exp.run_inference()
            elif args.task == "check":
                exp.run_check()
            else:
                for path in exp.write_norm_stats():
                    print(f"wrote {path}")
        except (DexdataError, CheckpointError, ConfigError) as e:  # bad data, checkpoint or settings: one line
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0


def exp_overrides(cls: type[BaseExp]) -> list[str]:
    """The methods ``cls`` defines beyond the registered Exp of its policy (or :class:`BaseExp`): what would be
    lost if the checkpoint's Exp were rebuilt as that Exp (saved in exp.json, checked when it is loaded). Every
    registered Exp in the MRO of ``cls`` registered itself when its class was defined, before ``cls`` was."""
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
