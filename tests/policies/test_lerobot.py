"""lerobot's real VLA policy classes behind :class:`LeRobotPolicy`, offline, with random weights.

Each test builds a *tiny* configuration of the real lerobot 0.6.1 policy class (SmolVLA, pi0, pi0.5, X-VLA) for
dynagrasp's features (cameras ``front``/``side``/``wrist`` as (3, 256, 256) floats in [0, 1], a 9-D state, a 7-D
action, H = 10), makes lerobot's own pre/post-processors from dataset-like statistics, saves policy and
processors in lerobot's checkpoint layout, loads that directory through ``LeRobotPolicy`` and calls
``chunk`` on a random batch of 2. Checked every time:

* shape (2, 10, 7), float32, finite; the loaded policy is frozen (eval mode, no parameter requires grad);
* the weights loaded are the saved ones (pi0/pi0.5's ``from_pretrained`` *prints and continues* with random
  weights when loading fails, so this is checked, not assumed);
* the chunk equals the in-memory policy + processors on the same batch (save/load round trip is exact);
* the post-processor un-normalises with the saved statistics (compared against the formula of the config's
  normalisation mode), and the instruction reaches the model (another task text gives another chunk);
* determinism: all four are flow-matching samplers that draw their initial noise from torch's *global* RNG
  (``LeRobotPolicy.chunk`` passes no noise), so seeding torch before ``chunk`` makes the chunk exactly
  reproducible, and another seed gives another chunk. The cache job must therefore seed torch per batch.

What lerobot reads besides the checkpoint, and how each test provides it offline (nothing is downloaded):

* **SmolVLA** — ``vlm_model_name`` is a Hub id *or a path*, and with ``load_vlm_weights=False`` only the VLM's
  config + processor + tokenizer are read. The test writes a tiny SmolVLM2-style directory
  (:func:`dynagrasp_data.testing.tiny_vlm.write_tiny_smolvlm`: 2-layer Llama text model of width 64, 1-layer
  vision encoder on 32 px images, word-level tokenizer with SmolVLM's special tokens, ``SmolVLMProcessor``) and
  points ``vlm_model_name`` at it. Fully real code path, nothing patched. Needs ``num2words`` (transformers'
  ``SmolVLMProcessor`` refuses to start without it), a dependency of this project for that reason.
* **pi0 / pi0.5** — two things cannot be configured:
  (1) the tokenizer name ``google/paligemma-3b-pt-224`` is hard-coded in lerobot's pi0/pi0.5 pre-processor
  (a gated Hub repository). The test serves a tiny stand-in tokenizer under that id from a *private* Hugging Face
  cache in ``tmp_path`` in offline mode (:func:`~dynagrasp_data.testing.tiny_vlm.place_in_hub_cache`), so the
  pre-processor runs unchanged, at creation and at load;
  (2) the model sizes: ``PI0Config``/``PI05Config`` accept only the variants ``gemma_300m`` / ``gemma_2b``, and
  ``PaliGemmaWithExpertModel`` hard-codes a SigLIP-so400m vision tower, a 257152-word vocabulary and a 2048-wide
  image projection — even the smallest real pi0 is ~3 B parameters (~13 GB in float32), far beyond a unit test.
  The test therefore shrinks exactly two module-level names of ``lerobot.policies.pi0[5].modeling_pi0[5]``
  with ``monkeypatch``: ``get_gemma_config`` (both Gemmas: width 32, 2 layers) and
  ``PaliGemmaForConditionalGenerationWithPiGemma`` (a subclass that shrinks the vision tower to 1 layer of width
  32 and sets the projection to the text width before building). Everything else — ``PI0Policy`` /
  ``PI05Policy``, ``PI0Pytorch`` / ``PI05Pytorch``, the Gemma/PaliGemma modules, the processors (pi0.5's state
  discretisation into the prompt and quantile normalisation included), ``from_pretrained``'s key remapping — is
  lerobot's real code. *Not run*: any real-size pi0/pi0.5, and the real PaliGemma tokenizer.
  ``test_pi_sizes_are_not_configurable`` fails once lerobot makes them configurable, so the patch can go.
* **X-VLA** — fully configurable: ``florence_config`` (the Florence-2 vision tower DaViT + BART encoder) is
  given tiny, and ``tokenizer_name`` points at a tiny local tokenizer directory. Nothing patched. The default
  ``action_mode="ee6d"`` head is 20-D: ``chunk`` refuses it with a ``ChunkShapeError`` naming 20-D actions. Two
  registered action modes yield 7-D chunks: ``"auto"`` (real dim from the action feature, 7, padded to
  ``max_action_dim=20`` inside the model) and ``"franka_joint7"`` (7 padded to 20); both pass.

The weights are random, so the values of the actions mean nothing; these tests pin the *interface*.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dynagrasp_data.policies import ChunkShapeError
from dynagrasp_data.policies.lerobot import LeRobotPolicy
from dynagrasp_data.testing.tiny_vlm import place_in_hub_cache, write_tiny_smolvlm, write_tokenizer

CAMS = ("front", "side", "wrist")
B, H = 2, 10
TASKS = ["pick up the red cube and place it in the blue basket", "catch the moving ball"]
PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"  # hard-coded in lerobot's pi0 / pi0.5 pre-processors


def _features():
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)) for c in CAMS}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (9,))
    return {"input_features": inputs, "output_features": {"action": PolicyFeature(FeatureType.ACTION, (7,))}}


def _stats() -> dict:
    """Statistics with every key lerobot's dataset stats have, computed from synthetic state/action samples."""
    rng = np.random.default_rng(0)
    samples = {
        "observation.state": rng.normal(0.3, 0.2, (500, 9)),
        "action": np.concatenate([rng.normal(0.0, 0.01, (500, 6)), rng.integers(0, 2, (500, 1))], axis=1),
    }
    stats = {}
    for key, x in samples.items():
        s = {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0), "count": np.array([len(x)])}
        for q in (1, 10, 50, 90, 99):
            s[f"q{q:02d}"] = np.quantile(x, q / 100, axis=0)
        stats[key] = {k: v.astype(np.float32) if k != "count" else v for k, v in s.items()}
    return stats


def _batch(tasks=TASKS) -> dict:
    g = torch.Generator().manual_seed(1)
    batch = {f"observation.images.{c}": torch.rand(B, 3, 256, 256, generator=g) for c in CAMS}
    batch["observation.state"] = 0.3 + 0.2 * torch.randn(B, 9, generator=g)
    batch["task"] = list(tasks)
    return batch


def _unnormalize(raw: np.ndarray, stats: dict, mode) -> np.ndarray:
    """lerobot's action un-normalisation for ``mode``, written out to check the post-processor against."""
    from lerobot.configs.types import NormalizationMode

    s = stats["action"]
    if mode == NormalizationMode.IDENTITY:
        return raw
    if mode == NormalizationMode.MEAN_STD:
        return raw * s["std"] + s["mean"]
    if mode == NormalizationMode.QUANTILES:
        return (raw + 1.0) * (s["q99"] - s["q01"]) / 2.0 + s["q01"]
    raise NotImplementedError(mode)


def _tokenizer_name(pipeline) -> str:
    from lerobot.processor import TokenizerProcessorStep

    (step,) = [s for s in pipeline.steps if isinstance(s, TokenizerProcessorStep)]
    return step.tokenizer_name


def _save_load_and_check(tmp_path, policy, stats, tokenizer_name: str) -> LeRobotPolicy:
    """Save ``policy`` + processors from ``stats``, load through LeRobotPolicy, run the shared checks."""
    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    ckpt = tmp_path / "pretrained_model"
    for obj in (policy, pre, post):
        obj.save_pretrained(ckpt)
    assert json.loads((ckpt / "config.json").read_text())["type"] == policy.config.type

    frozen = LeRobotPolicy(ckpt)
    assert frozen.type == policy.config.type and len(frozen.hash) == 64
    assert not frozen.policy.training and not any(p.requires_grad for p in frozen.policy.parameters())
    assert _tokenizer_name(frozen.pre) == tokenizer_name
    saved, loaded = policy.state_dict(), frozen.policy.state_dict()
    assert saved.keys() == loaded.keys()
    assert all(torch.equal(saved[k], loaded[k]) for k in saved), "the checkpoint's weights were not loaded"

    batch = _batch()
    torch.manual_seed(123)
    chunk = frozen.chunk_batch(batch)
    assert chunk.shape == (B, H, 7) and chunk.dtype == np.float32 and np.all(np.isfinite(chunk))
    torch.manual_seed(123)
    np.testing.assert_array_equal(frozen.chunk_batch(batch), chunk)  # same seed, same noise, same chunk
    torch.manual_seed(124)
    assert not np.allclose(frozen.chunk_batch(batch), chunk)  # the noise comes from torch's global RNG

    # Same as the in-memory policy and processors: the round trip through the checkpoint directory is exact.
    policy.eval()
    policy.reset()
    torch.manual_seed(123)
    with torch.inference_mode():
        direct = post(policy.predict_action_chunk(pre(dict(batch))))
    np.testing.assert_allclose(chunk, direct.numpy()[:, :H], rtol=1e-5, atol=1e-6)

    # The post-processor un-normalises with the saved statistics.
    frozen.policy.reset()
    torch.manual_seed(123)
    with torch.inference_mode():
        raw = frozen.policy.predict_action_chunk(frozen.pre(dict(batch))).numpy()[:, :H]
    mode = policy.config.normalization_mapping["ACTION"]
    np.testing.assert_allclose(chunk, _unnormalize(raw, stats, mode), rtol=1e-5, atol=1e-6)

    # The instruction reaches the model.
    torch.manual_seed(123)
    assert not np.allclose(frozen.chunk_batch(_batch(tasks=["push the green block left", "lift the yellow bottle"])), chunk)
    return frozen


# ---------------------------------------------------------------------------------------------------- SmolVLA


def test_tiny_smolvlm_directory_loads_with_the_auto_classes(tmp_path):
    from transformers import AutoConfig, AutoProcessor, AutoTokenizer

    d = write_tiny_smolvlm(tmp_path / "vlm", image_size=32, patch_size=8, scale_factor=2)
    config, processor, tokenizer = (cls.from_pretrained(d) for cls in (AutoConfig, AutoProcessor, AutoTokenizer))
    assert config.model_type == "smolvlm" and config.text_config.num_hidden_layers == 2
    assert type(processor).__name__ == "SmolVLMProcessor" and processor.image_seq_len == 4
    for name in ("image_token", "fake_image_token", "global_image_token", "end_of_utterance_token"):
        tid = getattr(processor.tokenizer, f"{name}_id")
        assert tokenizer.convert_ids_to_tokens(tid) == getattr(tokenizer, name)
    assert config.image_token_id == processor.image_token_id
    enc = tokenizer(["pick up the red cube\n"], padding="max_length", max_length=8)
    assert tokenizer.unk_token_id not in enc["input_ids"][0]
    with pytest.raises(ValueError, match="divisible"):
        write_tiny_smolvlm(tmp_path / "bad", image_size=24, patch_size=8, scale_factor=2)


def test_smolvla_through_frozen_policy(tmp_path):
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    vlm = write_tiny_smolvlm(tmp_path / "tiny-smolvlm", image_size=32, patch_size=8, scale_factor=2)
    cfg = SmolVLAConfig(**_features(), vlm_model_name=str(vlm), load_vlm_weights=False, chunk_size=H,
                        n_action_steps=H, num_vlm_layers=2, num_expert_layers=-1, self_attn_every_n_layers=2,
                        expert_width_multiplier=0.75, resize_imgs_with_padding=(32, 32), tokenizer_max_length=16,
                        num_steps=3, device="cpu")
    torch.manual_seed(0)
    policy = SmolVLAPolicy(cfg)
    _save_load_and_check(tmp_path, policy, _stats(), tokenizer_name=str(vlm))


# ------------------------------------------------------------------------------------------------ pi0 / pi0.5


@pytest.fixture
def paligemma_tokenizer_offline(tmp_path, monkeypatch):
    """A tiny stand-in tokenizer served offline as ``google/paligemma-3b-pt-224`` from a private HF cache."""
    import huggingface_hub.constants as hf_constants

    cache = tmp_path / "hf-cache"
    place_in_hub_cache(write_tokenizer(tmp_path / "stand-in-tokenizer", model_type="paligemma"), PALIGEMMA_TOKENIZER,
                       cache)
    monkeypatch.setattr(hf_constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(hf_constants, "HF_HUB_OFFLINE", True)
    return cache


def _shrink_pi(monkeypatch, modeling):
    """Tiny sizes for lerobot's hard-coded PaliGemma / Gemma-expert dimensions (see the module docstring)."""
    monkeypatch.setattr(modeling, "get_gemma_config", lambda variant: modeling.GemmaConfig(
        width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16))
    real = modeling.PaliGemmaForConditionalGenerationWithPiGemma

    class TinyVisionPaliGemma(real):
        def __init__(self, config):
            v = config.vision_config
            v.hidden_size, v.intermediate_size, v.num_hidden_layers, v.num_attention_heads = 32, 64, 1, 2
            v.patch_size = 8
            v.projection_dim = config.text_config.hidden_size  # lerobot sets 2048, the width of gemma_2b
            super().__init__(config)

    monkeypatch.setattr(modeling, "PaliGemmaForConditionalGenerationWithPiGemma", TinyVisionPaliGemma)


@pytest.mark.parametrize("kind", ["pi0", "pi05"])
def test_pi_through_frozen_policy(kind, tmp_path, monkeypatch, paligemma_tokenizer_offline):
    if kind == "pi0":
        from lerobot.policies.pi0 import modeling_pi0 as modeling
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as Config
    else:
        from lerobot.policies.pi05 import modeling_pi05 as modeling
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as Config
    _shrink_pi(monkeypatch, modeling)
    cfg = Config(**_features(), paligemma_variant="gemma_300m", action_expert_variant="gemma_300m",
                 image_resolution=(32, 32), chunk_size=H, n_action_steps=H, num_inference_steps=3,
                 tokenizer_max_length=48, device="cpu")
    torch.manual_seed(0)
    policy = (modeling.PI0Policy if kind == "pi0" else modeling.PI05Policy)(cfg)
    assert policy.model.paligemma_with_expert.paligemma.config.vision_config.num_hidden_layers == 1
    frozen = _save_load_and_check(tmp_path, policy, _stats(), tokenizer_name=PALIGEMMA_TOKENIZER)
    if kind == "pi05":  # pi0.5 writes the discretised (quantile-normalised) state into the prompt
        from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep

        assert any(isinstance(s, Pi05PrepareStateTokenizerProcessorStep) for s in frozen.pre.steps)
        assert cfg.normalization_mapping["ACTION"].value == "QUANTILES"


def test_pi_sizes_are_not_configurable():
    """Why the pi tests patch sizes: only the two real Gemma variants exist. Drop the patch when this fails."""
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    for Config in (PI0Config, PI05Config):
        for field in ("paligemma_variant", "action_expert_variant"):
            with pytest.raises(ValueError, match="variant"):
                Config(**{field: "gemma_tiny"})


# ---------------------------------------------------------------------------------------------------- X-VLA


def _tiny_xvla(tmp_path, action_mode: str):
    from lerobot.policies.xvla.configuration_xvla import XVLAConfig
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy
    from transformers import AutoTokenizer

    tok_dir = write_tokenizer(tmp_path / "tiny-tokenizer")
    tok = AutoTokenizer.from_pretrained(tok_dir)
    width = 32  # the BART width = the image projection width (X-VLA concatenates image and text tokens)
    florence = {
        "vision_config": {  # a two-stage DaViT: 32 px -> 8x8 -> 4x4 patches
            "depths": [1, 1], "patch_size": [7, 3], "patch_stride": [4, 2], "patch_padding": [3, 1],
            "patch_prenorm": [False, True], "embed_dim": [16, 32], "num_heads": [2, 2], "num_groups": [2, 2],
            "window_size": 2, "projection_dim": width, "max_position_embeddings": 8, "max_temporal_embeddings": 4,
            "drop_path_rate": 0.0,
        },
        "text_config": {
            "model_type": "bart", "vocab_size": len(tok), "d_model": width, "encoder_layers": 1, "decoder_layers": 1,
            "encoder_attention_heads": 2, "decoder_attention_heads": 2, "encoder_ffn_dim": 64, "decoder_ffn_dim": 64,
            "max_position_embeddings": 64, "pad_token_id": tok.pad_token_id, "bos_token_id": tok.bos_token_id,
            "eos_token_id": tok.eos_token_id,
        },
    }
    cfg = XVLAConfig(**_features(), florence_config=florence, tokenizer_name=str(tok_dir), tokenizer_max_length=16,
                     hidden_size=32, depth=1, num_heads=2, num_domains=2, len_soft_prompts=4, dim_time=8,
                     max_len_seq=128, action_mode=action_mode, num_denoising_steps=3, resize_imgs_with_padding=(32, 32),
                     chunk_size=H, n_action_steps=H, device="cpu")
    torch.manual_seed(0)
    return XVLAPolicy(cfg), tok_dir


def test_xvla_default_20d_head_is_refused(tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    policy, _ = _tiny_xvla(tmp_path, "ee6d")
    assert policy.config.action_mode == "ee6d" and policy.model.dim_action == 20
    pre, post = make_pre_post_processors(policy.config, dataset_stats=_stats())
    for obj in (policy, pre, post):
        obj.save_pretrained(tmp_path / "ckpt")
    frozen = LeRobotPolicy(tmp_path / "ckpt")
    with torch.inference_mode():
        raw = frozen.post(frozen.policy.predict_action_chunk(frozen.pre(_batch())))
    assert tuple(raw.shape) == (B, H, 20)  # a real forward of the 20-D head, after lerobot's post-processor
    with pytest.raises(ChunkShapeError, match="returned 20-D actions"):
        frozen.chunk_batch(_batch())


@pytest.mark.parametrize("action_mode", ["auto", "franka_joint7"])
def test_xvla_7d_action_modes_through_frozen_policy(action_mode, tmp_path):
    policy, tok_dir = _tiny_xvla(tmp_path, action_mode)
    assert policy.model.dim_action == 20  # padded inside the model, trimmed to 7 by the action space
    _save_load_and_check(tmp_path, policy, _stats(), tokenizer_name=str(tok_dir))


def test_every_registered_lerobot_policy_type_imports():
    """A fresh install brings every registered base policy's dependencies (diffusion needs ``diffusers``: lerobot's
    ``diffusion`` extra, once missing): lerobot's factory imports each policy class."""
    from lerobot.policies.factory import get_policy_class

    from dynagrasp_data.policies import POLICIES

    types = [POLICIES.get(n).lerobot_type for n in POLICIES.names() if POLICIES.get(n).weights and not POLICIES.get(n).trainer]
    assert {"act", "diffusion", "smolvla", "pi0", "pi05", "xvla"} <= set(types)
    for t in types:
        assert get_policy_class(t).name == t  # ImportError here: a missing extra in pyproject.toml


def test_diffusion_through_frozen_policy(tmp_path):
    """A tiny Diffusion Policy with finetune-base's chunk settings and a reduced input resolution, saved in lerobot's
    layout and loaded frozen: 10 x 7 chunks from 256 px frames, deterministic in the seed (DDPM/DDIM noise comes
    from torch's global generator)."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from dynagrasp_data.policies import POLICIES

    flags = dict(f.removeprefix("--policy.").split("=") for f in POLICIES.get("diffusion").train_flags)
    cfg = DiffusionConfig(**_features(), n_obs_steps=int(flags["n_obs_steps"]), horizon=int(flags["horizon"]),
                          n_action_steps=int(flags["n_action_steps"]), drop_n_last_frames=int(flags["drop_n_last_frames"]),
                          resize_shape=(32, 32), crop_ratio=1.0, down_dims=(16, 32), diffusion_step_embed_dim=16,
                          spatial_softmax_num_keypoints=8, pretrained_backbone_weights=None, use_group_norm=True,
                          num_inference_steps=3, device="cpu")
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg)
    stats = _stats()
    stats.update({f"observation.images.{c}": {"mean": np.full((3, 1, 1), 0.5, np.float32),
                                              "std": np.full((3, 1, 1), 0.25, np.float32),
                                              "min": np.zeros((3, 1, 1), np.float32),
                                              "max": np.ones((3, 1, 1), np.float32)} for c in CAMS})
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    ckpt = tmp_path / "pretrained_model"
    for obj in (policy, pre, post):
        obj.save_pretrained(ckpt)
    frozen = LeRobotPolicy(ckpt)
    assert frozen.type == "diffusion" and tuple(frozen.config.resize_shape) == (32, 32)
    assert not any(p.requires_grad for p in frozen.policy.parameters())
    a, b, c = frozen.chunk_batch(_batch(), seed=0), frozen.chunk_batch(_batch(), seed=0), frozen.chunk_batch(_batch(), seed=1)
    assert a.shape == (B, H, 7) and a.dtype == np.float32 and np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
