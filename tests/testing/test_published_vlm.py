"""The published-size SmolVLM2 stand-in: its files carry the published dimensions and load with the Auto classes.

Only the files are checked (config, tokenizer, processor); no model is built at this size here: that is
``bench/bench_vla_size.py``'s job.
"""

from __future__ import annotations

import pytest

from dynagrasp_data.testing import published_vlm
from dynagrasp_data.testing.published_vlm import write_published_smolvlm
from dynagrasp_data.testing.tiny_vlm import SMOLVLM_SPECIAL_TOKENS, build_tokenizer

INSTRUCTION = "pick up the red cube and place it in the blue basket\n"


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    from transformers import AutoConfig, AutoProcessor, AutoTokenizer

    d = write_published_smolvlm(tmp_path_factory.mktemp("vlm") / "smolvlm2-500m")
    return tuple(cls.from_pretrained(d) for cls in (AutoConfig, AutoTokenizer, AutoProcessor))


def test_config_has_the_published_dimensions(published):
    config, _, _ = published
    text, vision = config.text_config, config.vision_config
    assert config.model_type == "smolvlm" and text.model_type == "llama"
    assert (text.hidden_size, text.num_hidden_layers, text.num_attention_heads, text.num_key_value_heads,
            text.head_dim, text.intermediate_size, text.vocab_size) == (960, 32, 15, 5, 64, 2560, 49280)
    assert (text.hidden_act, text.rms_norm_eps, text.max_position_embeddings) == ("silu", 1e-5, 8192)
    assert not config.tie_word_embeddings and not text.tie_word_embeddings
    assert (vision.hidden_size, vision.num_hidden_layers, vision.num_attention_heads, vision.intermediate_size,
            vision.image_size, vision.patch_size) == (768, 12, 12, 3072, 512, 16)
    assert config.scale_factor == 4
    for key, value in {**published_vlm.TEXT, "vocab_size": published_vlm.VOCAB_SIZE}.items():
        if key != "rope_theta":  # transformers keeps it in rope_parameters
            assert getattr(text, key) == value, key
    assert text.rope_parameters["rope_theta"] == published_vlm.TEXT["rope_theta"]


def test_tokenizer_is_local_and_padded_to_the_published_vocabulary(published):
    config, tokenizer, _ = published
    assert len(tokenizer) == config.text_config.vocab_size == 49280
    for name, token in SMOLVLM_SPECIAL_TOKENS.items():
        assert getattr(tokenizer, name) == token and getattr(tokenizer, f"{name}_id") < 49280
    ids = tokenizer([INSTRUCTION])["input_ids"][0]
    assert tokenizer.unk_token_id not in ids
    assert ids == build_tokenizer(extra_special_tokens=SMOLVLM_SPECIAL_TOKENS)([INSTRUCTION])["input_ids"][0]


def test_processor_makes_64_tokens_per_512_px_image(published):
    config, _, processor = published
    assert type(processor).__name__ == "SmolVLMProcessor"
    assert processor.image_seq_len == (512 // 16 // 4) ** 2 == 64
    assert processor.image_token_id == config.image_token_id
    ip = processor.image_processor
    assert ip.size["longest_edge"] == 2048 and ip.max_image_size["longest_edge"] == 512 and ip.do_image_splitting


def test_vocab_size_below_the_tokenizers_own_is_refused():
    with pytest.raises(ValueError, match="smaller than the tokenizer's own"):
        build_tokenizer(vocab_size=10)
