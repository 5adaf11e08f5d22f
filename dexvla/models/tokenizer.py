"""Tokenizers: real HF tokenizer folders, or a tiny byte-level BPE trained here, plus the special tokens
every dexvla policy uses.

Special tokens (added when a tokenizer lacks them; the LLM's embeddings are resized to match):

- ``IMAGE_TOKEN`` ``<image>`` marks where a prompt's image tokens go (the processor expands it into
  one ``IMAGE_PAD`` per vision token, the model scatters image features into those slots);
- ``ACTION_QUERY`` ``<|action|>`` ends the prompt; its last hidden state is the cognition feature
  (CogACT, MemoryVLA) and OFT's action slots use it as their input;
- ``action_token(i)`` ``<|a_i|>`` for i < ``n_bins``: the discrete policy's action vocabulary (bins, or FAST tokens
  and their end token; pi0.5's FAST tokens too);
- ``state_token(i)`` ``<|s_i|>`` for i < ``n_state_bins``: pi0.5's discretized state in the prompt.

A tokenizer trained by :func:`train_tiny_tokenizer` is saved with every checkpoint and reloads with
``AutoTokenizer.from_pretrained(folder)``, like any HF tokenizer folder. :func:`load_tokenizer` refuses a
folder whose JSON names custom code (``auto_map``) and never lets ``transformers`` run any.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

from ..checkpoint_files import CheckpointError, MissingCheckpointFile, refuse_custom_code
from ..config import IMAGE_TOKEN  # the prompt template's placeholder, a special token here
from . import fast

IMAGE_PAD = "<|image_pad|>"
ACTION_QUERY = "<|action|>"
PAD_TOKEN = "<|pad|>"
EOS_TOKEN = "<|endoftext|>"
CORPUS_FILE = Path(__file__).with_name("tiny_corpus.txt")


def action_token(i: int) -> str:
    return f"<|a_{i}|>"


def state_token(i: int) -> str:
    return f"<|s_{i}|>"


def tiny_corpus() -> list[str]:
    """The embedded English text the tiny tokenizer learns its merges from (robot-instruction words)."""
    return [line for line in CORPUS_FILE.read_text().splitlines() if line.strip()]


def train_tiny_tokenizer(texts: Iterable[str] = (), vocab_size: int = 1024) -> PreTrainedTokenizerFast:
    """A byte-level BPE tokenizer trained on the embedded corpus plus ``texts`` (e.g. a dataset's prompts).

    Byte-level, so any string encodes; deterministic for the same inputs."""
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=[PAD_TOKEN, EOS_TOKEN],
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    corpus = tiny_corpus() + sorted(set(texts))
    tok.train_from_iterator(corpus, trainer=trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token=PAD_TOKEN, eos_token=EOS_TOKEN)


def load_tokenizer(path: str | Path) -> PreTrainedTokenizerBase:
    """A tokenizer from a local HF folder (a model's folder or a checkpoint's), carrying the FAST action tokenizer
    the folder's ``fast_tokenizer.json`` holds, if any (:mod:`dexvla.models.fast`). CheckpointError (one line) for a
    folder that is missing, names custom code (checked first: its code never runs) or holds no tokenizer."""
    path = Path(path)
    if not path.is_dir():
        raise MissingCheckpointFile(f"{path}: no tokenizer folder")
    refuse_custom_code(path)
    try:
        tok = AutoTokenizer.from_pretrained(str(path), local_files_only=True, trust_remote_code=False)
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{path}: cannot load a tokenizer: {' '.join(str(e).split())}") from None
    return fast.attach_saved(tok, path)


def add_special_tokens(tok: PreTrainedTokenizerBase, n_bins: int = 0, n_state_bins: int = 0) -> PreTrainedTokenizerBase:
    """Add the dexvla tokens (and ``n_bins`` action tokens, ``n_state_bins`` state tokens) that ``tok`` lacks; sets a
    pad token."""
    if tok.pad_token is None:
        tok.add_special_tokens({"pad_token": tok.eos_token or PAD_TOKEN})
    if tok.eos_token is None:
        tok.add_special_tokens({"eos_token": EOS_TOKEN})
    vocab = tok.get_vocab()
    wanted: list[str] = ([IMAGE_TOKEN, IMAGE_PAD, ACTION_QUERY] + [action_token(i) for i in range(n_bins)]
                         + [state_token(i) for i in range(n_state_bins)])
    missing = [t for t in wanted if t not in vocab]
    if missing:
        tok.add_tokens(missing, special_tokens=True)
    return tok


def token_id(tok: PreTrainedTokenizerBase, token: str) -> int:
    ids = tok.convert_tokens_to_ids([token])
    if not ids or ids[0] is None or ids[0] == tok.unk_token_id:
        raise KeyError(f"the tokenizer has no {token!r} token (call add_special_tokens)")
    return int(ids[0])


def _consecutive_ids(tok: PreTrainedTokenizerBase, names: list[str], what: str) -> list[int]:
    ids = [token_id(tok, name) for name in names]
    if ids != list(range(ids[0], ids[0] + len(ids))):
        raise ValueError(f"{what} tokens must have consecutive ids")
    return ids


def action_token_ids(tok: PreTrainedTokenizerBase, n_bins: int) -> list[int]:
    return _consecutive_ids(tok, [action_token(i) for i in range(n_bins)], "action")


def state_token_ids(tok: PreTrainedTokenizerBase, n_bins: int) -> list[int]:
    return _consecutive_ids(tok, [state_token(i) for i in range(n_bins)], "state")


def prompt_texts(prompts: Sequence[str], template: str) -> list[str]:
    return [template.format(prompt=p) for p in prompts]
