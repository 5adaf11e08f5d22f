"""FAST action tokens: a normalized action chunk compressed by a per-dimension DCT, then cut into tokens of a BPE
vocabulary fitted on the training data's chunks.

Encoding a chunk [T, d] (T steps, d real action dims, normalized):

1. the DCT-II over time of each dim, orthonormal (``scipy.fft.dct(type=2, norm="ortho")``): coefficient c[k, j] of
   frequency k and dim j;
2. q = round(c * scale), clipped to the integer range [low, high] the fitting data took;
3. q flattened frequency-major (every dim's frequency 0, then every dim's frequency 1, ...): low frequencies first;
4. each integer one character (U+4E00 + q - low), the string cut into ids of a BPE vocabulary of at most
   ``vocab_size`` tokens, fitted with ``tokenizers`` once per training run (:func:`fit_on_datasets`); a merge needs
   ``min_frequency`` occurrences in the fitting chunks, so a small dataset gets a smaller vocabulary of tokens that
   recur rather than tokens that each memorize one chunk.

Decoding inverts each step and never fails: ids outside the vocabulary are skipped; a sequence giving fewer than
T * d integers is zero-padded (the missing high frequencies are 0), a longer one is cut.

Error bound. Rounding moves each coefficient by at most 1 / (2 scale). The DCT is orthonormal, so per dim the
time-domain error has the coefficient error's L2 norm, at most sqrt(T) / (2 scale): every step's error is at most
sqrt(T) / (2 scale), and the mean absolute error over a dim's T steps (<= its RMS) at most 1 / (2 scale). Chunks
whose coefficients fall outside [low, high] also lose what the clipping takes.

Padding: only the real dims are encoded (``action_dim_mask``), and the steps past an episode's end
(``action_is_pad``) hold the last real step's action (:func:`real_chunk`), so padded targets never change a token.

The fitted tokenizer is saved as ``fast_tokenizer.json`` in a tokenizer folder (``output_dir/tokenizer/`` during
training, every checkpoint's folder): :func:`dexvla.models.tokenizer.load_tokenizer` attaches it to the prompt
tokenizer it loads (:func:`attached`), and :func:`dexvla.train.checkpoint.save_checkpoint` writes it back
(:func:`save_attached`). JSON only: format, settings, integer range and the ``tokenizers`` BPE model.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Sequence

import numpy as np
from tokenizers import Tokenizer, models, trainers

from ..checkpoint_files import CheckpointError, one_line, read_json_file
from ..data.fsio import write_atomic
from ..fields import Config

if TYPE_CHECKING:
    from ..data.reader import DexdataReader
    from ..data.transforms import Pipeline

log = logging.getLogger("dexvla.fast")

FAST_FILE = "fast_tokenizer.json"
FORMAT = "dexvla-fast"
VERSION = 1
CHAR_BASE = 0x4E00  # the character of integer ``low``
MAX_VALUES = 0x9FFF - 0x4E00 + 1  # the CJK block the characters come from
ATTRIBUTE = "dexvla_fast"  # where a prompt tokenizer carries its FAST tokenizer


@dataclass
class FastConfig(Config):
    """FAST action tokens (dexvla.models.fast): per-dim DCT of the chunk, scaled and rounded, then a BPE vocabulary.

    Args:
        vocab_size: BPE tokens the vocabulary may hold (the LLM reserves this many action tokens, plus one end
            token); it must cover the integer values the data's scaled coefficients take (>= 2).
        scale: coefficients are multiplied by this before rounding (> 0): a decoded step is off by at most
            sqrt(horizon) / (2 scale), a chunk's mean absolute error at most 1 / (2 scale).
        max_tokens: the longest token sequence, end token included, trained on and decoded (>= 2; longer targets are
            cut, with a warning).
        fit_chunks: training chunks the vocabulary is fitted on, drawn at random with trainer.seed (>= 1).
        min_frequency: occurrences in those chunks a BPE merge needs (>= 1); the vocabulary stops short of vocab_size
            when no pair is that frequent.
    """

    vocab_size: int = 1024
    scale: float = 10.0
    max_tokens: int = 256
    fit_chunks: int = 10000
    min_frequency: int = 10

    def __post_init__(self) -> None:
        if self.vocab_size < 2 or self.vocab_size > MAX_VALUES:
            raise ValueError(f"model.fast.vocab_size must be in 2..{MAX_VALUES}, got {self.vocab_size}")
        if not self.scale > 0:
            raise ValueError(f"model.fast.scale must be > 0, got {self.scale}")
        if self.max_tokens < 2:
            raise ValueError(f"model.fast.max_tokens must be >= 2, got {self.max_tokens}")
        if self.fit_chunks < 1:
            raise ValueError(f"model.fast.fit_chunks must be >= 1, got {self.fit_chunks}")
        if self.min_frequency < 1:
            raise ValueError(f"model.fast.min_frequency must be >= 1, got {self.min_frequency}")


def dct_integers(chunk: np.ndarray, scale: float) -> np.ndarray:
    """round(DCT-II(chunk) * scale) per dim over time, flattened frequency-major: int64 [T * d]."""
    from scipy.fft import dct  # (0.4 s to import: only where chunks are encoded)

    x = np.asarray(chunk, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"a FAST chunk is [horizon, dims], got shape {x.shape}")
    return np.rint(dct(x, type=2, norm="ortho", axis=0) * scale).astype(np.int64).reshape(-1)


def real_chunk(actions: np.ndarray, dim_mask: np.ndarray | None = None, is_pad: np.ndarray | None = None) -> np.ndarray:
    """What FAST encodes of a padded target chunk [T, D]: its real dims, the padded steps holding the last real step."""
    x = np.asarray(actions, dtype=np.float32)
    if dim_mask is not None:
        x = x[:, np.asarray(dim_mask, dtype=bool)]
    if is_pad is not None:
        pad = np.asarray(is_pad, dtype=bool)
        real = np.flatnonzero(~pad)
        if len(real) and pad.any():
            x = x.copy()
            x[pad] = x[real[-1]]
    return x


class FastTokenizer:
    """A fitted FAST tokenizer: ``encode`` a chunk into ids in [0, vocab_size), ``decode`` any ids back to a chunk.

    ``end_id`` (= the configured vocab_size) is the id after the vocabulary that policies use as their end token."""

    def __init__(self, bpe: Tokenizer, scale: float, vocab_size: int, min_frequency: int, horizon: int, low: int,
                 high: int):
        self.bpe, self.scale, self.vocab_size, self.horizon = bpe, float(scale), int(vocab_size), int(horizon)
        self.min_frequency, self.low, self.high = int(min_frequency), int(low), int(high)

    @property
    def end_id(self) -> int:
        return self.vocab_size

    def fitted_as(self, cfg: FastConfig, horizon: int) -> bool:
        """Whether this tokenizer was fitted with these settings."""
        return self.settings() == (cfg.vocab_size, float(cfg.scale), cfg.min_frequency, horizon)

    def settings(self) -> tuple[int, float, int, int]:
        """(vocab_size, scale, min_frequency, horizon): what it was fitted with."""
        return self.vocab_size, self.scale, self.min_frequency, self.horizon

    # ---------------------------------------------------------------- fitting
    @classmethod
    def fit(cls, chunks: Sequence[np.ndarray], cfg: FastConfig) -> FastTokenizer:
        """A vocabulary fitted on ``chunks`` (each [T, d], normalized; T the same for all)."""
        if not len(chunks):
            raise ValueError("no action chunks to fit the FAST vocabulary on")
        horizons = sorted({len(c) for c in chunks})
        if len(horizons) != 1:
            raise ValueError(f"FAST chunks must share one horizon, got {horizons}")
        ints = [dct_integers(c, cfg.scale) for c in chunks]
        low = int(min(q.min() for q in ints if q.size))
        high = int(max(q.max() for q in ints if q.size))
        values = high - low + 1
        if values > cfg.vocab_size:
            raise ValueError(f"model.fast.vocab_size={cfg.vocab_size}: the data's DCT coefficients x {cfg.scale} take "
                             f"{values} integer values ({low}..{high}), more than the vocabulary holds; raise "
                             "model.fast.vocab_size or lower model.fast.scale")
        bpe = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(vocab_size=cfg.vocab_size, special_tokens=[], show_progress=False,
                                      min_frequency=cfg.min_frequency,
                                      initial_alphabet=[chr(CHAR_BASE + i) for i in range(values)])
        fast = cls(bpe, cfg.scale, cfg.vocab_size, cfg.min_frequency, horizons[0], low, high)
        bpe.train_from_iterator([fast._text(q) for q in ints], trainer=trainer)
        return fast

    # ---------------------------------------------------------------- encoding
    def _text(self, ints: np.ndarray) -> str:
        return "".join(map(chr, (np.clip(ints, self.low, self.high) - self.low + CHAR_BASE).tolist()))

    def _check(self, chunk: np.ndarray) -> None:
        if len(chunk) != self.horizon:
            raise ValueError(f"this FAST tokenizer encodes chunks of {self.horizon} steps, got {len(chunk)}")

    def encode(self, chunk: np.ndarray) -> list[int]:
        """Token ids of one normalized chunk [T, d]."""
        self._check(chunk)
        return self.bpe.encode(self._text(dct_integers(chunk, self.scale))).ids

    def encode_batch(self, chunks: Sequence[np.ndarray]) -> list[list[int]]:
        for c in chunks:
            self._check(c)
        texts = [self._text(dct_integers(c, self.scale)) for c in chunks]
        return [e.ids for e in self.bpe.encode_batch(texts)]

    def decode(self, ids: Iterable[int], dims: int) -> np.ndarray:
        """The chunk [T, dims] (float32) of any id sequence: unknown ids skipped, missing coefficients zero."""
        from scipy.fft import idct

        pieces = (self.bpe.id_to_token(i) for i in (int(i) for i in ids) if 0 <= i < self.bpe.get_vocab_size())
        codes = np.array([ord(c) for p in pieces if p is not None for c in p], dtype=np.int64) - CHAR_BASE
        ints = codes[(codes >= 0) & (codes <= self.high - self.low)] + self.low
        need = self.horizon * dims
        coeffs = np.zeros(need, dtype=np.float64)
        coeffs[:min(need, len(ints))] = ints[:need]
        chunk = idct(coeffs.reshape(self.horizon, dims) / self.scale, type=2, norm="ortho", axis=0)
        return chunk.astype(np.float32)

    # ---------------------------------------------------------------- files
    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "scale": self.scale, "vocab_size": self.vocab_size,
                "min_frequency": self.min_frequency, "horizon": self.horizon, "low": self.low, "high": self.high,
                "bpe": json.loads(self.bpe.to_str())}

    @classmethod
    def from_json(cls, data: Any, where: str) -> FastTokenizer:
        """The tokenizer of a ``fast_tokenizer.json`` object; CheckpointError naming ``where`` and the field."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CheckpointError(f"{where}: not a FAST tokenizer (format must be {FORMAT!r})")
        if data.get("version") != VERSION:
            raise CheckpointError(f"{where}: version {data.get('version')!r}, this dexvla reads {VERSION}")
        kinds = {"scale": (int, float), "vocab_size": int, "min_frequency": int, "horizon": int, "low": int,
                 "high": int, "bpe": dict}
        for key, kind in kinds.items():
            if not isinstance(data.get(key), kind) or isinstance(data.get(key), bool):
                raise CheckpointError(f"{where}: field {key!r} missing or not a {getattr(kind, '__name__', 'number')}")
        if data["scale"] <= 0 or data["horizon"] < 1 or not 0 <= data["high"] - data["low"] < data["vocab_size"]:
            raise CheckpointError(f"{where}: scale, horizon or the range low..high is out of bounds")
        try:
            bpe = Tokenizer.from_str(json.dumps(data["bpe"]))
        except Exception as e:  # noqa: BLE001 - tokenizers raises plain Exceptions for a bad model
            raise CheckpointError(f"{where}: field 'bpe' is not a tokenizers model: {one_line(e)}") from None
        if bpe.get_vocab_size() > data["vocab_size"]:
            raise CheckpointError(f"{where}: the BPE model holds {bpe.get_vocab_size()} tokens, more than "
                                  f"vocab_size {data['vocab_size']}")
        return cls(bpe, data["scale"], data["vocab_size"], data["min_frequency"], data["horizon"], data["low"],
                   data["high"])

    def save(self, folder: str | Path) -> Path:
        path = Path(folder) / FAST_FILE
        write_atomic(path, json.dumps(self.to_json()))
        return path

    @classmethod
    def load(cls, folder: str | Path) -> FastTokenizer:
        folder = Path(folder)
        return cls.from_json(read_json_file(folder, FAST_FILE), str(folder / FAST_FILE))


# -------------------------------------------------------------------- riding with the prompt tokenizer
def attach(tokenizer: Any, fast: FastTokenizer | None) -> Any:
    """``tokenizer`` carrying ``fast`` (what FAST policies read, and what a checkpoint saves beside it)."""
    setattr(tokenizer, ATTRIBUTE, fast)
    return tokenizer


def attached(tokenizer: Any) -> FastTokenizer | None:
    return getattr(tokenizer, ATTRIBUTE, None)


def attach_saved(tokenizer: Any, folder: str | Path) -> Any:
    """``tokenizer`` with the FAST tokenizer saved in ``folder``, if there is one."""
    if (Path(folder) / FAST_FILE).exists():
        attach(tokenizer, FastTokenizer.load(folder))
    return tokenizer


def save_attached(tokenizer: Any, folder: str | Path) -> None:
    """Write the FAST tokenizer ``tokenizer`` carries (if any) into ``folder``."""
    fast = attached(tokenizer)
    if fast is not None:
        fast.save(folder)


def required(tokenizer: Any, cfg: FastConfig, horizon: int, who: str) -> FastTokenizer:
    """The FAST tokenizer ``tokenizer`` carries, fitted with ``cfg`` for chunks of ``horizon`` steps; CheckpointError
    naming the file it comes from when it is missing or was fitted otherwise."""
    fast = attached(tokenizer)
    where = Path(getattr(tokenizer, "name_or_path", "") or "the tokenizer folder") / FAST_FILE
    if fast is None:
        raise CheckpointError(f"{where}: missing; {who} needs the FAST tokenizer fitted on the training data's "
                              "chunks (training writes it into output_dir/tokenizer/ and every checkpoint)")
    if not fast.fitted_as(cfg, horizon):
        wanted = (cfg.vocab_size, cfg.scale, cfg.min_frequency, horizon)
        raise CheckpointError(f"{where}: fitted with (vocab_size, scale, min_frequency, horizon) {fast.settings()}; "
                              f"model.fast and model.horizon say {wanted}")
    return fast


# -------------------------------------------------------------------- fitting once per training run
def dataset_chunks(reader: DexdataReader, pipeline: Pipeline, limit: int, seed: int = 0) -> list[np.ndarray]:
    """Up to ``limit`` normalized chunks of the dataset as the policy trains on them (:func:`real_chunk` of what
    ``pipeline`` makes of a frame's state and future actions; no video is decoded), frames drawn with ``seed``."""
    horizon = pipeline.horizon
    n = len(reader)
    picks = np.sort(np.random.default_rng(seed).choice(n, size=min(limit, n), replace=False))
    chunks, table, table_ep = [], None, -1
    for index in picks.tolist():
        ep, t = reader.locate(index)
        if ep != table_ep:
            table, table_ep = reader.table(ep), ep
        s = pipeline({"state": table.state[t], "actions": table.action[t:t + horizon]})
        chunks.append(real_chunk(s["actions"], s.get("action_dim_mask"), s.get("action_is_pad")))
    return chunks


def fit_on_datasets(sources: Sequence[tuple[DexdataReader, Pipeline, float]], cfg: FastConfig,
                    seed: int = 0) -> FastTokenizer:
    """The FAST tokenizer of a training run: fitted on ``cfg.fit_chunks`` chunks of the datasets, ``(reader,
    pipeline, weight)`` each, shared among them by weight (at least one each); the vocabulary and the sequence
    lengths are logged, with a warning when chunks take more than ``cfg.max_tokens`` tokens."""
    total = sum(w for _, _, w in sources)
    chunks = [c for reader, pipeline, w in sources
              for c in dataset_chunks(reader, pipeline, max(1, round(cfg.fit_chunks * w / total)), seed)]
    fast = FastTokenizer.fit(chunks, cfg)
    lengths = [len(ids) for ids in fast.encode_batch(chunks)]
    log.info("FAST tokens: %d chunks of %s fitted a vocabulary of %d tokens (integers %d..%d); %.1f tokens a chunk "
             "(at most %d)", len(chunks), ", ".join(str(r.root) for r, _, _ in sources), fast.bpe.get_vocab_size(),
             fast.low, fast.high, float(np.mean(lengths)), max(lengths))
    if max(lengths) + 1 > cfg.max_tokens:
        log.warning("FAST tokens: %d of %d chunks take more than model.fast.max_tokens=%d tokens with the end token; "
                    "they are cut", sum(n + 1 > cfg.max_tokens for n in lengths), len(lengths), cfg.max_tokens)
    return fast
