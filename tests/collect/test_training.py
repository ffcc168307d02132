"""lerobot's ACT trains on a collected dataset (two optimizer steps, tiny config, CPU)."""

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.factory import make_policy, make_pre_post_processors

from dynagrasp_data.features import ACTION


def test_two_act_training_steps(tiny_base_root):
    cfg = ACTConfig(
        chunk_size=10,
        n_action_steps=10,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=8,
        pretrained_backbone_weights=None,  # no download; a randomly initialised resnet18
        device="cpu",
    )
    meta = LeRobotDataset("dynagrasp/base-2", root=tiny_base_root / "base-2").meta
    ds = LeRobotDataset(
        "dynagrasp/base-2",
        root=tiny_base_root / "base-2",
        delta_timestamps={ACTION: [k / meta.fps for k in range(cfg.chunk_size)]},
    )
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    assert set(policy.config.image_features) == {f"observation.images.{c}" for c in ("front", "side", "wrist")}
    gen = torch.Generator().manual_seed(0)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, shuffle=True, num_workers=0, generator=gen)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in policy.parameters()]
    policy.train()
    losses = []
    for step, batch in enumerate(loader):
        loss, _ = policy.forward(pre(batch))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if step == 1:
            break
    assert len(losses) == 2 and all(torch.isfinite(torch.tensor(losses)))
    assert any(not torch.equal(a, b.detach()) for a, b in zip(before, policy.parameters(), strict=True))
