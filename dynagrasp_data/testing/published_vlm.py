"""A local, randomly initialised stand-in for the VLM SmolVLA is built on, at its published size.

lerobot's SmolVLA reads the configuration, processor and tokenizer of ``HuggingFaceTB/SmolVLM2-500M-Video-Instruct``
(``SmolVLAConfig.vlm_model_name``). :func:`write_published_smolvlm` writes a directory with that model's published
architecture — so that ``SmolVLAConfig(vlm_model_name=<dir>, load_vlm_weights=False)`` builds a SmolVLA of the real
size, with the real compute and memory per chunk, without the Hub:

=====================  =================================================================================
part                   published dimensions (:data:`TEXT`, :data:`VISION`, :data:`SCALE_FACTOR`)
=====================  =================================================================================
text model             Llama (SmolLM2-360M): width 960, 32 layers, 15 attention heads of 64, 5 key/value
                       heads, MLP 2560 (SiLU), vocabulary 49280, RMSNorm eps 1e-5, untied embeddings
vision encoder         SigLIP (base, patch 16, 512 px): width 768, 12 layers, 12 heads, MLP 3072
connector              pixel shuffle by 4: 1024 patches -> 64 tokens per image, projected to 960
image processor        longest edge 2048, split into 512 px tiles (lerobot's SmolVLA resizes its
                       inputs itself, so this only matters to code that runs the processor)
=====================  =================================================================================

What is *not* the published model: the weights are random (nothing is downloaded; a SmolVLA built on it with
``load_vlm_weights=False`` gets random VLM weights, as lerobot does when it trains the expert from scratch), and the
tokenizer is the word-level one of :mod:`dynagrasp_data.testing.tiny_vlm` padded with filler words to the published
vocabulary size — so the embedding and output layers have the published shapes, but an instruction is split into
whole words, not SmolLM2's byte-level BPE pieces (a few more or fewer tokens per instruction), and the special tokens
sit at other ids. The actions of a policy built on it mean nothing; its cost is the real one.
"""

from __future__ import annotations

from pathlib import Path

from dynagrasp_data.testing.tiny_vlm import write_smolvlm

#: the Hub id whose architecture :func:`write_published_smolvlm` reproduces (SmolVLAConfig's default vlm_model_name)
PUBLISHED_ID = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"
#: the text model's configuration (a Llama); the token ids come from the local tokenizer
TEXT = {
    "hidden_size": 960,
    "intermediate_size": 2560,
    "num_hidden_layers": 32,
    "num_attention_heads": 15,
    "num_key_value_heads": 5,
    "head_dim": 64,
    "hidden_act": "silu",
    "max_position_embeddings": 8192,
    "rms_norm_eps": 1e-5,
    "rope_theta": 100000.0,
    "attention_bias": False,
    "mlp_bias": False,
    "tie_word_embeddings": False,
}
VOCAB_SIZE = 49280
#: the vision encoder's configuration (SigLIP-style)
VISION = {
    "hidden_size": 768,
    "intermediate_size": 3072,
    "num_hidden_layers": 12,
    "num_attention_heads": 12,
    "image_size": 512,
    "patch_size": 16,
    "hidden_act": "gelu_pytorch_tanh",
    "layer_norm_eps": 1e-6,
}
#: the connector's pixel-shuffle factor: (512 / 16 / 4)**2 = 64 tokens per image
SCALE_FACTOR = 4
#: the image processor's resize target (longest edge, px) before it splits an image into VISION["image_size"] tiles
LONGEST_EDGE = 2048


def write_published_smolvlm(out: str | Path) -> Path:
    """A SmolVLM2 directory at ``out`` with the published dimensions of :data:`PUBLISHED_ID` (config, local
    word-level tokenizer padded to 49280 tokens, processor); loadable with ``AutoConfig`` / ``AutoTokenizer`` /
    ``AutoProcessor.from_pretrained``. See the module docstring for what differs from the published model."""
    return write_smolvlm(out, TEXT, VISION, SCALE_FACTOR, vocab_size=VOCAB_SIZE, longest_edge=LONGEST_EDGE,
                         image_splitting=True)
