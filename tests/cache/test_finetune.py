import json

import pytest

from dynagrasp_data.cache.adapters import FrozenLeRobotPolicy
from dynagrasp_data.cache.finetune import FinetuneConfig, lerobot_train_command, run_finetune
from dynagrasp_data.cache.policies import resolve_policy_path


def test_epoch_budgets_follow_the_paper():
    assert FinetuneConfig(vla="act", ckpt="coarse").budget_epochs == pytest.approx(0.5)
    assert FinetuneConfig(vla="smolvla", ckpt="fine").budget_epochs == pytest.approx(4.5)
    assert FinetuneConfig(vla="pi05", ckpt="fine").budget_epochs == pytest.approx(2.5)
    with pytest.raises(ValueError, match="no weights"):
        FinetuneConfig(vla="reactive", ckpt="fine")
    cmd = lerobot_train_command(FinetuneConfig(vla="smolvla", ckpt="fine"), "dynagrasp/x", "/d", 100, "/run")
    assert "--policy.path=lerobot/smolvla_base" in cmd and "--steps=100" in cmd
    cmd = lerobot_train_command(FinetuneConfig(vla="act", ckpt="coarse"), "dynagrasp/x", "/d", 5, "/run")
    assert "--policy.type=act" in cmd and "--policy.pretrained_backbone_weights=null" in cmd


@pytest.mark.slow
def test_finetune_act_two_steps_through_lerobot_train(tiny_root, tmp_path):
    cfg = FinetuneConfig(vla="act", ckpt="coarse", root=tiny_root, tasks=["base-2", "speed-1"], out=tmp_path, steps=2,
                         batch_size=2, extra_args=["--policy.dim_model=64", "--policy.dim_feedforward=128",
                                                   "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1"])
    model_dir = run_finetune(cfg)
    assert model_dir == tmp_path / "act" / "coarse" / "pretrained_model"
    record = json.loads((tmp_path / "act" / "coarse" / "training_record.json").read_text())
    assert record["steps"] == 2 and record["frames"] > 100 and len(record["datasets"]) == 2
    assert (tiny_root / "_merged").is_dir()  # two tasks were merged for lerobot-train
    assert resolve_policy_path("act", "coarse", root=tmp_path) == model_dir
    policy = FrozenLeRobotPolicy(model_dir)
    assert policy.hash == record["hash"]
    with pytest.raises(FileExistsError):
        run_finetune(cfg)
