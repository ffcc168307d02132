"""Pre/post-processors of ``dynagrasp_diffusion``: Diffusion's own (normalisation by the dataset's statistics)."""

from __future__ import annotations

from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors


def make_dynagrasp_diffusion_pre_post_processors(config, dataset_stats=None):
    return make_diffusion_pre_post_processors(config, dataset_stats=dataset_stats)
