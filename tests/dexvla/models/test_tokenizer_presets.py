"""Tokenizers (tiny BPE, special tokens, HF round trip) and towers built from presets or local HF folders."""

from __future__ import annotations

import pytest
import torch
from transformers import AutoTokenizer, Qwen2Config, Qwen2ForCausalLM, SiglipVisionConfig, SiglipVisionModel

from dexvla.models.presets import build_llm, build_vision, llm_from_arch, vision_from_arch
from dexvla.models.tokenizer import (ACTION_QUERY, IMAGE_PAD, action_token_ids, add_special_tokens, load_tokenizer,
                                     token_id, train_tiny_tokenizer)
from dexvla.models.vision import VisionTower


def test_tiny_tokenizer_is_deterministic_and_byte_level(tmp_path):
    a = train_tiny_tokenizer(["pick up the red cube"], vocab_size=400)
    b = train_tiny_tokenizer(["pick up the red cube"], vocab_size=400)
    assert a.get_vocab() == b.get_vocab()
    text = "grasp the ünïcode mug 🤖 42"
    assert a.decode(a(text)["input_ids"]) == text  # byte-level: anything round-trips
    add_special_tokens(a, n_bins=8)
    ids = action_token_ids(a, 8)
    assert ids == list(range(ids[0], ids[0] + 8))
    a.save_pretrained(str(tmp_path))
    back = load_tokenizer(tmp_path)
    assert isinstance(AutoTokenizer.from_pretrained(str(tmp_path), local_files_only=True), type(back))
    assert back("stack the cube")["input_ids"] == a("stack the cube")["input_ids"]
    assert token_id(back, IMAGE_PAD) == token_id(a, IMAGE_PAD) and token_id(back, ACTION_QUERY) > 0
    with pytest.raises(KeyError, match="no '<\\|a_8\\|>' token"):
        action_token_ids(back, 10)


def test_load_tokenizer_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no tokenizer folder"):
        load_tokenizer(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="cannot load a tokenizer"):
        load_tokenizer(tmp_path / "empty")


def test_towers_from_local_hf_folders(tmp_path):
    """Real weights load from folders (what users with checkpoints do), and match what was saved."""
    torch.manual_seed(0)
    llm = Qwen2ForCausalLM(Qwen2Config(vocab_size=300, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                                       num_attention_heads=4, num_key_value_heads=2))
    llm.save_pretrained(tmp_path / "llm")
    vis = SiglipVisionModel(SiglipVisionConfig(hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                                               num_attention_heads=4, image_size=32, patch_size=16))
    vis.save_pretrained(tmp_path / "vis")
    loaded = build_llm(str(tmp_path / "llm"), vocab_size=310)  # grows the vocabulary for added tokens
    assert loaded.get_input_embeddings().num_embeddings == 310
    torch.testing.assert_close(loaded.model.layers[0].mlp.up_proj.weight, llm.model.layers[0].mlp.up_proj.weight)
    tower, family = build_vision(str(tmp_path / "vis"), 32)
    assert family == "siglip"
    torch.testing.assert_close(tower.state_dict()["embeddings.patch_embedding.weight"],
                               vis.state_dict()["embeddings.patch_embedding.weight"])
    with pytest.raises(ValueError, match="takes 32px images"):
        build_vision(str(tmp_path / "vis"), 64)
    with pytest.raises(ValueError, match="neither a preset"):
        build_llm("no-such-model", 10)
    # a checkpoint rebuilds the same architecture from the recorded configs alone
    again = llm_from_arch(loaded.config.to_dict())
    assert sum(p.numel() for p in again.parameters()) == sum(p.numel() for p in loaded.parameters())
    v2, fam2 = vision_from_arch(tower.config.to_dict())
    assert fam2 == "siglip" and v2.config.hidden_size == 64


@pytest.mark.parametrize("name", ["siglip-tiny", "clip-tiny"])
def test_vision_tower_features_and_film(name):
    torch.manual_seed(0)
    tower = VisionTower(name, 32)
    images = torch.randint(0, 256, (2, 3, 48, 40, 3), dtype=torch.uint8)  # resized to 32 inside
    feats = tower(images)
    assert feats.shape == (2, 3 * tower.tokens_per_image, tower.hidden_size) and tower.tokens_per_image == 4
    film = torch.zeros(2, 2, tower.hidden_size)
    torch.testing.assert_close(tower(images, film=film), feats)  # zero FiLM is the identity
    film[:, 0] = 0.5
    assert not torch.allclose(tower(images, film=film), feats)
    feats.sum().backward()
    unused = [n for n, p in tower.named_parameters() if p.grad is None]
    assert not unused, unused  # CLIP's last layer / SigLIP's head are cut: every parameter is used
