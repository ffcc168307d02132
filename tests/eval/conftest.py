import pytest


def save_tiny_dynawm(path, variant: str = "full", seed: int = 0):
    """A randomly initialised ``debug``-size DynaWM with fitted normalisers, saved with ``save_pretrained``."""
    import torch

    from dynagrasp_data.model import DynaWM, make_config

    torch.manual_seed(seed)
    model = DynaWM(make_config("debug", variant))
    g = torch.Generator().manual_seed(seed)
    chunks = torch.randn(64, 10, 7, generator=g) * 0.01
    chunks[..., 6] = torch.rand(64, 10, generator=g)
    model.fit_normalizers(chunks, chunks + 0.002 * torch.randn(64, 10, 7, generator=g), torch.randn(64, 9, generator=g) * 0.3)
    return model.save_pretrained(path)


@pytest.fixture(scope="session")
def tiny_dynawm(tmp_path_factory):
    return save_tiny_dynawm(tmp_path_factory.mktemp("dynawm") / "tiny")


def save_tiny_act(out):
    """A randomly initialised ACT (small transformer, ResNet-18 from scratch) with hand-made normalisation stats."""
    import numpy as np
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    cams = ("front", "side", "wrist")
    feats = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)) for c in cams}
    feats["observation.state"] = PolicyFeature(FeatureType.STATE, (9,))
    cfg = ACTConfig(input_features=feats, output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
                    chunk_size=10, n_action_steps=10, dim_model=32, dim_feedforward=64, n_heads=2, n_encoder_layers=1,
                    n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, device="cpu")
    image = {"mean": np.full((3, 1, 1), 0.5, np.float32), "std": np.full((3, 1, 1), 0.25, np.float32)}
    stats = {f"observation.images.{c}": image for c in cams}
    stats["observation.state"] = {"mean": np.zeros(9, np.float32), "std": np.ones(9, np.float32)}
    stats["action"] = {"mean": np.zeros(7, np.float32), "std": np.full(7, 0.01, np.float32)}
    torch.manual_seed(0)
    policy = ACTPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    for obj in (policy, pre, post):
        obj.save_pretrained(out)
    return out
