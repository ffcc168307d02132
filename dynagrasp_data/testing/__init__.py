"""Test scaffolding that tests, benchmarks and the demo share, kept out of the library proper.

* :mod:`.checkpoints`: :func:`~.checkpoints.init_act_checkpoint` and :func:`~.checkpoints.init_diffusion_checkpoint`,
  untrained ACT and Diffusion Policy checkpoints in lerobot's layout.
* :mod:`.tiny_vlm`: a tiny SmolVLM (random weights) and tokenizers, so SmolVLA, pi0, pi0.5 and X-VLA run offline.
"""
