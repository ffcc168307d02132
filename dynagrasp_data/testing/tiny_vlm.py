"""Tiny, randomly initialised, fully local stand-ins for the VLM files that lerobot's VLA policies read by name.

lerobot's VLAs do not only load their own checkpoint; they also read files of the vision-language model they are
built on, named by a Hub id:

=========  ===============================================  =============================================
policy     what lerobot loads by name                       where the name comes from
=========  ===============================================  =============================================
smolvla    config + processor (+ tokenizer) of              ``SmolVLAConfig.vlm_model_name`` (a Hub id or
           ``HuggingFaceTB/SmolVLM2-500M-Video-Instruct``   a local directory)
pi0, pi05  tokenizer of ``google/paligemma-3b-pt-224``      hard-coded in lerobot's pre-processor
xvla       tokenizer of ``facebook/bart-large``             ``XVLAConfig.tokenizer_name``
=========  ===============================================  =============================================

With no Hub access those files must be on disk. This module writes small, self-consistent replacements — built
offline with the ``tokenizers`` library and transformers' own config/processor classes, nothing downloaded — so
that a policy can be constructed, saved, re-loaded and run end to end on a CPU in seconds (tests, docs, smoke
runs). They are *not* the real models: the vocabularies are a few hundred words and the weights are random, so
the actions they produce are meaningless. Real checkpoints need the real files (see the README).

* :func:`build_tokenizer` — a word-level fast tokenizer with the given special tokens.
* :func:`write_tokenizer` — the same, saved to a directory loadable with ``AutoTokenizer.from_pretrained``.
* :func:`write_smolvlm` — a SmolVLM2-style directory (config, tokenizer, processor) of any dimensions, loadable
  with ``AutoConfig`` / ``AutoTokenizer`` / ``AutoProcessor.from_pretrained``: what ``SmolVLAConfig.vlm_model_name``
  may point at together with ``load_vlm_weights=False``.
* :func:`write_tiny_smolvlm` — :func:`write_smolvlm` at a tiny size (a few layers of width 64, 32 px images).
  :mod:`dynagrasp_data.testing.published_vlm` writes the published size of the VLM SmolVLA is built on.
* :func:`place_in_hub_cache` — copies such a directory into a Hugging Face cache under a Hub id, so that code
  which loads that id by name (lerobot's pi0/pi0.5 pre-processor) resolves it offline (``HF_HUB_OFFLINE=1``).
  Only ever point it at a private, throw-away cache: the files there are *not* the real repository's.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

# Words the tokenizers know besides single characters; anything else maps to <unk>. Enough for instructions
# like "pick up the red cube and place it in the blue basket" and pi0.5's "Task: ..., State: 12 250 ...;".
_WORDS = (
    "a an and the it its of in on to into onto from with at by up down left right front back top bottom near far "
    "pick place put grasp lift move push drop catch grab hold release stack sort follow chase reach take give "
    "cube ball box block object objects item target basket bin tray bowl plate cup can bottle table gripper arm "
    "red green blue yellow orange purple pink black white gray grey brown small large big moving fast slow "
    "first second then next last one two three four all each every that this is are be "
    "task state action user assistant image images"
).split()
# Special tokens SmolVLM's processor and lerobot's SmolVLA read off the tokenizer (as attributes and ids).
SMOLVLM_SPECIAL_TOKENS = {
    "image_token": "<image>",
    "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
    "video_token": "<video>",
}


def build_tokenizer(
    extra_special_tokens: dict[str, str] | None = None,
    words: tuple[str, ...] | list[str] = _WORDS,
    pad: str = "<pad>",
    unk: str = "<unk>",
    bos: str = "<bos>",
    eos: str = "<eos>",
    model_max_length: int = 512,
    vocab_size: int | None = None,
):
    """A small word-level ``PreTrainedTokenizerFast`` built offline.

    Lower-cases, splits on whitespace and punctuation, and knows ``words``, every digit string 0..255 (pi0.5
    writes the discretised state as such numbers), printable ASCII characters and the special tokens.
    ``extra_special_tokens`` maps attribute names to tokens (e.g. ``{"image_token": "<image>"}``); each becomes
    ``tokenizer.<name>`` and ``tokenizer.<name>_id``, as on the real SmolVLM tokenizer. ``vocab_size`` pads the
    vocabulary with filler words (``<unused0>``, ``<unused1>``, ...) to exactly that many tokens, so that a model
    whose embedding has a real model's vocabulary size gets a tokenizer of that length; the filler words never
    occur in text, so the encoding of an instruction is the same as without them.
    """
    from tokenizers import Tokenizer, normalizers, pre_tokenizers
    from tokenizers.models import WordLevel
    from transformers import PreTrainedTokenizerFast

    extra = dict(extra_special_tokens or {})
    specials = [pad, unk, bos, eos, *extra.values()]
    vocab: dict[str, int] = {}
    for tok in [*specials, *words, *(str(i) for i in range(256)), *(chr(c) for c in range(33, 127))]:
        vocab.setdefault(tok, len(vocab))
    if vocab_size is not None:
        if vocab_size < len(vocab):
            raise ValueError(f"vocab_size={vocab_size} is smaller than the tokenizer's own {len(vocab)} tokens")
        vocab.update({f"<unused{i}>": n for i, n in enumerate(range(len(vocab), vocab_size))})
    backend = Tokenizer(WordLevel(vocab, unk_token=unk))
    backend.normalizer = normalizers.Lowercase()
    backend.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    return PreTrainedTokenizerFast(
        tokenizer_object=backend, pad_token=pad, unk_token=unk, bos_token=bos, eos_token=eos,
        extra_special_tokens=extra or None, model_max_length=model_max_length,
    )


def write_tokenizer(out: str | Path, model_type: str | None = None, **kwargs) -> Path:
    """:func:`build_tokenizer` (``kwargs``) saved to ``out``; ``AutoTokenizer.from_pretrained(out)`` loads it.

    ``model_type`` (e.g. ``"paligemma"``) also writes that model type's default ``config.json``, as the real
    repository has one: ``AutoTokenizer`` reads a Hub id's config first and, offline, fails if it is not cached.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    build_tokenizer(**kwargs).save_pretrained(out)
    if model_type is not None:
        from transformers import AutoConfig

        AutoConfig.for_model(model_type).save_pretrained(out)
    return out


def write_smolvlm(
    out: str | Path,
    text: dict,
    vision: dict,
    scale_factor: int,
    vocab_size: int | None = None,
    longest_edge: int | None = None,
    image_splitting: bool = False,
) -> Path:
    """A SmolVLM2-style directory at ``out``: ``config.json``, tokenizer and processor files, of any dimensions.

    ``text`` holds the text model's config fields (a Llama: ``hidden_size``, ``num_hidden_layers``, ...; the token
    ids and the vocabulary size are filled in from the tokenizer), ``vision`` the vision encoder's (SigLIP-style:
    ``hidden_size``, ..., ``image_size``, ``patch_size``). Each image becomes ``(image_size / patch_size)**2`` patch
    tokens, which the connector pixel-shuffles by ``scale_factor`` into ``(image_size / patch_size /
    scale_factor)**2`` tokens (the processor's ``image_seq_len``). The tokenizer is :func:`build_tokenizer`'s
    word-level one with SmolVLM's special tokens, padded to ``vocab_size`` tokens where given. The image processor
    resizes the longest edge to ``longest_edge`` (default ``image_size``) and, with ``image_splitting``, cuts
    larger images into ``image_size`` tiles. No weights are written: point ``SmolVLAConfig(vlm_model_name=str(out),
    load_vlm_weights=False)`` at it and lerobot builds the VLM from this config with random weights.
    """
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    image_size, patch_size = vision["image_size"], vision["patch_size"]
    grid = image_size // patch_size
    if image_size % patch_size or grid % scale_factor:
        raise ValueError(f"image_size/patch_size ({image_size}/{patch_size}) must be an integer divisible by "
                         f"scale_factor={scale_factor}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tokenizer = build_tokenizer(extra_special_tokens=SMOLVLM_SPECIAL_TOKENS, vocab_size=vocab_size)
    text = {"model_type": "llama", **text, "vocab_size": len(tokenizer), "pad_token_id": tokenizer.pad_token_id,
            "bos_token_id": tokenizer.bos_token_id, "eos_token_id": tokenizer.eos_token_id}
    config = SmolVLMConfig(
        text_config=text, vision_config=dict(vision), scale_factor=scale_factor,
        image_token_id=tokenizer.convert_tokens_to_ids(SMOLVLM_SPECIAL_TOKENS["image_token"]),
        pad_token_id=tokenizer.pad_token_id,
    )
    config.save_pretrained(out)
    tile = {"longest_edge": image_size}
    image_processor = SmolVLMImageProcessor(
        size={"longest_edge": longest_edge or image_size}, max_image_size=tile, do_image_splitting=image_splitting,
    )
    video_processor = SmolVLMVideoProcessor(size=tile, max_image_size=tile)
    processor = SmolVLMProcessor(
        image_processor=image_processor, tokenizer=tokenizer, video_processor=video_processor,
        image_seq_len=(grid // scale_factor) ** 2,
    )
    processor.save_pretrained(out)
    return out


def write_tiny_smolvlm(
    out: str | Path,
    image_size: int = 32,
    patch_size: int = 8,
    scale_factor: int = 2,
    hidden_size: int = 64,
    num_layers: int = 2,
    num_heads: int = 4,
    num_kv_heads: int = 2,
    vision_hidden_size: int = 32,
    vision_layers: int = 1,
) -> Path:
    """:func:`write_smolvlm` at a tiny size: a ``num_layers``-layer Llama text model of width ``hidden_size``, a
    ``vision_layers``-layer vision encoder of width ``vision_hidden_size`` on ``image_size`` px images cut into
    ``patch_size`` patches, and the word-level tokenizer's few hundred words. Point ``SmolVLAConfig(
    vlm_model_name=str(out), load_vlm_weights=False, resize_imgs_with_padding=(image_size, image_size))`` at it.
    """
    text = dict(
        hidden_size=hidden_size, intermediate_size=2 * hidden_size, num_hidden_layers=num_layers,
        num_attention_heads=num_heads, num_key_value_heads=num_kv_heads, head_dim=hidden_size // num_heads,
        max_position_embeddings=512, rms_norm_eps=1e-5, rope_theta=10000.0, tie_word_embeddings=False,
    )
    vision = dict(
        hidden_size=vision_hidden_size, intermediate_size=2 * vision_hidden_size, num_hidden_layers=vision_layers,
        num_attention_heads=2, image_size=image_size, patch_size=patch_size,
    )
    return write_smolvlm(out, text, vision, scale_factor)


def place_in_hub_cache(src: str | Path, repo_id: str, cache_dir: str | Path) -> Path:
    """Copy the files of directory ``src`` into the Hugging Face cache ``cache_dir`` as model repo ``repo_id``.

    Writes the cache layout ``huggingface_hub`` resolves offline (``models--<org>--<name>/refs/main`` naming a
    snapshot folder holding the files). The snapshot name is a hash of the files, flagged as local. Returns the
    snapshot directory. Use a private cache only (e.g. a test's ``tmp_path`` with ``HF_HUB_CACHE`` pointed at it):
    the files are stand-ins, not the real repository's.
    """
    src, cache_dir = Path(src), Path(cache_dir)
    files = sorted(p for p in src.rglob("*") if p.is_file())
    h = hashlib.sha1(b"dynagrasp-local-stand-in")
    for f in files:
        h.update(f.relative_to(src).as_posix().encode())
        h.update(f.read_bytes())
    repo = cache_dir / ("models--" + repo_id.replace("/", "--"))
    snapshot = repo / "snapshots" / h.hexdigest()
    for f in files:
        dst = snapshot / f.relative_to(src)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f, dst)
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(h.hexdigest())
    return snapshot
