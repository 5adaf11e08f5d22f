"""FAST action tokens: the round trip's error stays inside the rounding bound on chunks of twin-collected data, any id
sequence decodes to a chunk, padding never changes a token, and the fitted tokenizer round-trips through its JSON file
(and through the prompt tokenizer that carries it) while damaged files are refused naming the file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dexvla.checkpoint_files import CheckpointError
from dexvla.config import ActionConfig
from dexvla.data.reader import DexdataReader
from dexvla.data.stats import compute_norm_stats
from dexvla.models.fast import (FAST_FILE, FastConfig, FastTokenizer, attach, attached, dataset_chunks, dct_integers,
                                real_chunk, required)
from dexvla.models.tokenizer import load_tokenizer, train_tiny_tokenizer
from dexvla.policies.base import PolicyConfig
from dexvla.policies.recipe import build_pipeline
from dexvla.policies.types import DatasetInfo

HORIZON = 16


@pytest.fixture(scope="module")
def twin_chunks(twin_dataset):
    """Every frame's normalized 16-step chunk of three pick_cube episodes, as a pi0.5 run trains on them (absolute,
    quantile-normalized, unclipped)."""
    reader = DexdataReader(twin_dataset)
    stats = compute_norm_stats(reader, action_mode="absolute", horizon=HORIZON, progress=False)
    action = ActionConfig(mode="absolute", clip=None)
    info = DatasetInfo.of(reader, [c.key for c in reader.meta.cameras])
    pipeline = build_pipeline(action, PolicyConfig(horizon=HORIZON), stats, info)
    return dataset_chunks(reader, pipeline, limit=len(reader))


def round_trip_errors(fast: FastTokenizer, chunks: list[np.ndarray]) -> np.ndarray:
    ids = fast.encode_batch(chunks)
    return np.stack([np.abs(fast.decode(i, c.shape[1]) - c) for i, c in zip(ids, chunks)])


@pytest.mark.parametrize("scale", [5.0, 10.0, 40.0])
def test_round_trip_error_is_bounded_by_the_rounding(twin_chunks, scale):
    """Rounding moves each DCT coefficient by at most 1/(2 scale); the orthonormal DCT keeps the L2 norm of that
    error per dim, so a step is off by at most sqrt(T)/(2 scale) and a dim's mean error is at most 1/(2 scale)."""
    fast = FastTokenizer.fit(twin_chunks, FastConfig(scale=scale))
    err = round_trip_errors(fast, twin_chunks)  # [N, T, d]
    max_bound, mean_bound = math.sqrt(HORIZON) / (2 * scale), 1 / (2 * scale)
    tokens = np.mean([len(ids) for ids in fast.encode_batch(twin_chunks)])
    print(f"\nFAST round trip, scale {scale}: {len(twin_chunks)} twin chunks of {twin_chunks[0].shape}, a vocabulary "
          f"of {fast.bpe.get_vocab_size()}, {tokens:.1f} tokens a chunk; max error {err.max():.5f} (bound "
          f"{max_bound:.5f}), mean {err.mean():.5f} (per-dim bound {mean_bound:.5f})")
    assert err.max() <= max_bound + 1e-5
    assert err.mean(axis=1).max() <= mean_bound + 1e-5  # each chunk's each dim
    assert err.max() > 0.05 * max_bound  # the rounding is there: the bound is not met by a lossless coder


def test_tokens_compress_the_coefficients(twin_chunks):
    fast = FastTokenizer.fit(twin_chunks, FastConfig())
    lengths = [len(ids) for ids in fast.encode_batch(twin_chunks)]
    coefficients = twin_chunks[0].size
    assert max(lengths) < coefficients / 2, (np.mean(lengths), coefficients)
    assert all(0 <= i < fast.bpe.get_vocab_size() for ids in fast.encode_batch(twin_chunks) for i in ids)


def test_coefficients_are_low_frequency_first():
    t = np.linspace(0, 1, 8)
    chunk = np.stack([np.full(8, 0.5), np.cos(np.pi * t)], axis=1)  # dim 0 constant, dim 1 a slow wave
    q = dct_integers(chunk, 10.0).reshape(8, 2)
    assert q[0, 0] != 0 and (q[1:, 0] == 0).all()  # frequency-major: row k is frequency k of every dim
    assert abs(q[1, 1]) == np.abs(q[:, 1]).max()


def test_any_id_sequence_decodes_to_a_chunk(twin_chunks):
    fast = FastTokenizer.fit(twin_chunks[:50], FastConfig(vocab_size=256))
    d = twin_chunks[0].shape[1]
    ids = fast.encode(twin_chunks[0])
    for bad in ([], [10 ** 6, -3], ids[: len(ids) // 2], ids * 3, [fast.end_id] * 4, [-1] + ids):
        chunk = fast.decode(bad, d)
        assert chunk.shape == (HORIZON, d) and chunk.dtype == np.float32 and np.isfinite(chunk).all()
    np.testing.assert_array_equal(fast.decode([], d), 0)  # no coefficient: the zero chunk
    np.testing.assert_allclose(fast.decode([-1] + ids + [10 ** 6], d), fast.decode(ids, d))  # unknown ids skipped
    np.testing.assert_allclose(fast.decode(ids * 3, d), fast.decode(ids, d))  # what is past T*d is cut


def test_padding_never_changes_the_tokens():
    rng = np.random.default_rng(0)
    chunk = rng.uniform(-1, 1, (6, 4)).astype(np.float32)
    dims, pad = np.array([True, False, True, False]), np.array([False] * 4 + [True] * 2)
    junk = chunk.copy()
    junk[:, ~dims] = 7.0
    junk[pad] = -5.0
    held = real_chunk(junk, dims, pad)
    np.testing.assert_array_equal(held, real_chunk(chunk, dims, pad))
    np.testing.assert_array_equal(held[4:], np.repeat(chunk[3:4, dims], 2, axis=0))  # the last real step, held
    assert held.shape == (6, 2)


def test_fitting_is_deterministic_and_the_file_round_trips(twin_chunks, tmp_path):
    cfg = FastConfig(vocab_size=300)
    a, b = FastTokenizer.fit(twin_chunks, cfg), FastTokenizer.fit(twin_chunks, cfg)
    assert a.to_json() == b.to_json()
    path = a.save(tmp_path)
    assert path.name == FAST_FILE and json.loads(path.read_text())["format"] == "dexvla-fast"
    loaded = FastTokenizer.load(tmp_path)
    assert loaded.fitted_as(cfg, HORIZON) and not loaded.fitted_as(FastConfig(vocab_size=300, scale=5.0), HORIZON)
    assert loaded.encode_batch(twin_chunks) == a.encode_batch(twin_chunks)


def test_the_prompt_tokenizer_carries_it_through_its_folder(twin_chunks, tmp_path):
    tok = train_tiny_tokenizer(["pick"], vocab_size=300)
    tok.save_pretrained(str(tmp_path))
    assert attached(load_tokenizer(tmp_path)) is None
    cfg = FastConfig(vocab_size=300)
    with pytest.raises(CheckpointError, match=f"{tmp_path / FAST_FILE}: missing"):
        required(load_tokenizer(tmp_path), cfg, HORIZON, "a test")
    FastTokenizer.fit(twin_chunks, cfg).save(tmp_path)
    fast = required(load_tokenizer(tmp_path), cfg, HORIZON, "a test")
    assert fast.encode(twin_chunks[0]) == FastTokenizer.load(tmp_path).encode(twin_chunks[0])
    with pytest.raises(CheckpointError, match=r"fitted with .* \(300, 10.0, 10, 16\); .* \(300, 10.0, 10, 8\)"):
        required(load_tokenizer(tmp_path), cfg, 8, "a test")
    assert attached(attach(tok, None)) is None


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(format="other"), "not a FAST tokenizer"),
    (lambda d: d.update(version=9), "version 9"),
    (lambda d: d.pop("low"), "field 'low' missing"),
    (lambda d: d.update(scale=True), "field 'scale' missing or not a number"),
    (lambda d: d.update(high=10 ** 6), "out of bounds"),
    (lambda d: d["bpe"].update(model=[1, 2]), "field 'bpe' is not a tokenizers model"),
])
def test_a_damaged_file_is_refused_naming_it(twin_chunks, tmp_path, edit, message):
    FastTokenizer.fit(twin_chunks[:50], FastConfig(vocab_size=256)).save(tmp_path)
    data = json.loads((tmp_path / FAST_FILE).read_text())
    edit(data)
    (tmp_path / FAST_FILE).write_text(json.dumps(data))
    with pytest.raises(CheckpointError, match=f"{tmp_path / FAST_FILE}: .*{message}"):
        FastTokenizer.load(tmp_path)


def test_a_vocabulary_too_small_for_the_data_is_refused(twin_chunks):
    with pytest.raises(ValueError, match=r"model.fast.vocab_size=8: the data's DCT coefficients x 10.0 take \d+ "):
        FastTokenizer.fit(twin_chunks, FastConfig(vocab_size=8))
    with pytest.raises(ValueError, match="one horizon"):
        FastTokenizer.fit([np.zeros((4, 2)), np.zeros((5, 2))], FastConfig())
    with pytest.raises(ValueError, match="encodes chunks of 16 steps, got 4"):
        FastTokenizer.fit(twin_chunks, FastConfig()).encode(np.zeros((4, 2)))


@pytest.mark.parametrize("field, value", [("vocab_size", 1), ("scale", 0.0), ("max_tokens", 1), ("fit_chunks", 0),
                                          ("min_frequency", 0)])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"model.fast.{field} must be"):
        FastConfig(**{field: value})
