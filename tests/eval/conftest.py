import pytest


def save_tiny_dynawm(path, variant: str = "full", seed: int = 0, random_head: bool = False):
    """A randomly initialised ``debug``-size DynaWM with fitted normalisers, saved with ``save_pretrained``.

    At initialisation the output layers are zero, so the model ignores its inputs; ``random_head`` draws them too,
    for tests that must notice a wrong input (frames, state, base chunk)."""
    import torch

    from dynagrasp_data.model import DynaWM, make_config

    torch.manual_seed(seed)
    model = DynaWM(make_config("debug", variant))
    g = torch.Generator().manual_seed(seed)
    chunks = torch.randn(64, 10, 7, generator=g) * 0.01
    chunks[..., 6] = torch.rand(64, 10, generator=g)
    model.fit_normalizers(chunks, chunks + 0.002 * torch.randn(64, 10, 7, generator=g), torch.randn(64, 9, generator=g) * 0.3)
    if random_head:
        with torch.no_grad():
            for w in model.parameters():
                if not w.any():
                    w.copy_(0.05 * torch.randn(w.shape, generator=g))
    return model.save_pretrained(path)


@pytest.fixture(scope="session")
def tiny_dynawm(tmp_path_factory):
    return save_tiny_dynawm(tmp_path_factory.mktemp("dynawm") / "tiny")


def save_tiny_act(out):
    """A randomly initialised tiny ACT (ResNet-18 from scratch) with hand-made normalisation stats."""
    import numpy as np

    from dynagrasp_data.cache.finetune import init_act_checkpoint

    image = {"mean": np.full((3, 1, 1), 0.5, np.float32), "std": np.full((3, 1, 1), 0.25, np.float32)}
    stats = {f"observation.images.{c}": image for c in ("front", "side", "wrist")}
    stats["observation.state"] = {"mean": np.zeros(9, np.float32), "std": np.ones(9, np.float32)}
    stats["action"] = {"mean": np.zeros(7, np.float32), "std": np.full(7, 0.01, np.float32)}
    init_act_checkpoint(stats, out, dim_model=32, dim_feedforward=64, n_heads=2, n_encoder_layers=1,
                        n_decoder_layers=1, use_vae=False)
    return out
