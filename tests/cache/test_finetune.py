import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from dynagrasp_data.cache.finetune import FinetuneConfig, lerobot_train_command, merged_dataset, run_finetune
from dynagrasp_data.policies import checkpoint_hash, resolve_policy_path
from dynagrasp_data.policies.lerobot import LeRobotPolicy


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
    assert not any(a.startswith("--policy.optimizer_lr") for a in cmd)  # the policy's own default
    cmd = lerobot_train_command(FinetuneConfig(vla="diffusion", ckpt="coarse", lr=3e-4), "dynagrasp/x", "/d", 5, "/run")
    assert "--policy.optimizer_lr=0.0003" in cmd
    with pytest.raises(ValueError, match="--lr must be in"):
        FinetuneConfig(vla="act", ckpt="coarse", lr=0)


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
    moved = tmp_path / "moved"  # the same datasets elsewhere merge under the same repo id (a killed run resumes)
    for t in ("base-2", "speed-1"):
        shutil.copytree(tiny_root / t, moved / t)
    repo_id, merged_root = merged_dataset(moved, ["base-2", "speed-1"])
    assert f"--dataset.repo_id={repo_id}" in record["command"] and merged_root.parent == moved / "_merged"
    assert resolve_policy_path("act", "coarse", root=tmp_path) == model_dir
    policy = LeRobotPolicy(model_dir)
    assert policy.hash == record["hash"]
    with pytest.raises(FileExistsError):
        run_finetune(cfg)


@pytest.mark.slow
def test_interrupted_finetune_resumes_from_its_last_checkpoint(tiny_root, tmp_path):
    tiny = ["--policy.dim_model=64", "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1",
            "--policy.n_decoder_layers=1"]
    dest = tmp_path / "act" / "coarse"
    (dest / "run").mkdir(parents=True)
    (dest / "run" / "stray.txt").write_text("a run killed before its first checkpoint")
    cfg = dict(vla="act", ckpt="coarse", root=tiny_root, tasks=["base-2"], out=tmp_path, batch_size=2, extra_args=tiny)
    run_finetune(FinetuneConfig(**cfg, steps=2, save_every=1))  # the checkpoint-less run dir is replaced
    assert not (dest / "run" / "stray.txt").exists()
    assert sorted(p.name for p in (dest / "run" / "checkpoints").iterdir()) == ["000001", "000002", "last"]
    # as if a 3-step run had been killed after its step-2 checkpoint: no final model, no record
    shutil.rmtree(dest / "pretrained_model")
    (dest / "training_record.json").unlink()
    lines = []
    model_dir = run_finetune(FinetuneConfig(**cfg, steps=3, save_every=1), log=lines.append)
    assert "resuming the interrupted run at step 2" in lines[-1]
    record = json.loads((dest / "training_record.json").read_text())
    assert record["resumed_from_step"] == 2 and record["steps"] == 3
    step = json.loads((dest / "run" / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
    assert step["step"] == 3 and (dest / "run" / "checkpoints" / "000003").is_dir()
    assert LeRobotPolicy(model_dir).hash == record["hash"]
    # killed after the final copy, before the record: the model is made again from the step-3 checkpoint
    (dest / "training_record.json").unlink()
    run_finetune(FinetuneConfig(**cfg, steps=3, save_every=1), log=lines.append)
    assert json.loads((dest / "training_record.json").read_text())["resumed_from_step"] == 3
    assert checkpoint_hash(model_dir) == record["hash"]
    # a checkpoint of another setting is refused, and kept
    shutil.rmtree(model_dir)
    with pytest.raises(FileExistsError, match="another setting.*batch_size"):
        run_finetune(FinetuneConfig(**{**cfg, "batch_size": 4}, steps=4))
    with pytest.raises(FileExistsError, match="already at step 3, past the 2"):
        run_finetune(FinetuneConfig(**cfg, steps=2))
    assert (dest / "run" / "checkpoints" / "000003").is_dir()


@pytest.mark.slow
@pytest.mark.parametrize("vla", ["act", "diffusion"])
def test_a_resumed_finetune_ends_at_the_weights_of_an_uninterrupted_one(tiny_root, tmp_path, vla):
    """Killed after its step-2 checkpoint and resumed to step 4, a fine-tune is bit-identical to one run straight to
    step 4 (lerobot-train alone drifts: its loader draws a seed from the global RNG after the restore; measured
    max |weight difference| 3e-5 for ACT, 1.6e-6 for Diffusion, see ``resumable_train``)."""
    from safetensors.torch import load_file

    tiny = {"act": ["--policy.dim_model=64", "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1",
                    "--policy.n_decoder_layers=1"],
            "diffusion": ["--policy.diffusion_step_embed_dim=16", "--policy.spatial_softmax_num_keypoints=8"]}[vla]
    knobs = {} if vla == "act" else dict(resize=32, down_dims=(16, 32), sampler="ddim", inference_steps=2,
                                         obs_steps=2, obs_stride=5)

    def cfg(out, steps):
        return FinetuneConfig(vla=vla, ckpt="coarse", root=tiny_root, tasks=["base-2"], out=out, batch_size=2,
                              steps=steps, save_every=2, extra_args=tiny, **knobs)

    straight = run_finetune(cfg(tmp_path / "straight", 4))
    run_finetune(cfg(tmp_path / "resumed", 2))
    dest = tmp_path / "resumed" / vla / "coarse"  # as if a 4-step run had been killed after its step-2 checkpoint
    shutil.rmtree(dest / "pretrained_model")
    (dest / "training_record.json").unlink()
    lines = []
    resumed = run_finetune(cfg(tmp_path / "resumed", 4), log=lines.append)
    assert "resuming the interrupted run at step 2" in lines[-1]
    a, b = load_file(straight / "model.safetensors"), load_file(resumed / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_private_loader_generators_leave_the_global_rng_to_the_policy():
    """Creating a loader's iterator draws its base seed from the loader's generator; with the entry point's patch a
    loader without one no longer touches the global RNG."""
    from dynagrasp_data.cache.resumable_train import use_private_loader_generators

    data = torch.utils.data.TensorDataset(torch.arange(4.0))
    torch.manual_seed(0)
    iter(torch.utils.data.DataLoader(data))
    drawn = torch.rand(1)
    torch.manual_seed(0)
    assert not torch.equal(drawn, torch.rand(1))  # the plain loader moved the global RNG on
    init = torch.utils.data.DataLoader.__init__
    try:
        use_private_loader_generators()
        use_private_loader_generators()  # idempotent
        torch.manual_seed(0)
        iter(torch.utils.data.DataLoader(data))
        drawn = torch.rand(1)
        torch.manual_seed(0)
        assert torch.equal(drawn, torch.rand(1))
        g = torch.Generator().manual_seed(5)  # a generator given explicitly is kept
        assert torch.utils.data.DataLoader(data, generator=g).generator is g
    finally:
        torch.utils.data.DataLoader.__init__ = init


class _FakeLerobotTrain:
    """Stands in for the lerobot-train subprocess: writes the checkpoint of step ``step`` and exits ``rc``
    (-9: killed by SIGKILL, as when a session or an OOM killer stops a multi-hour fine-tune)."""

    def __init__(self, step: int, rc: int):
        self.step, self.rc, self.commands, self.envs = step, rc, [], []

    def __call__(self, cmd, stdout, stderr, env):
        import subprocess

        self.commands.append(cmd)
        self.envs.append(env)
        run_dir = next(a.split("=", 1)[1] for a in cmd if a.startswith("--output_dir="))
        ckpt = Path(run_dir) / "checkpoints" / f"{self.step:06d}"
        (ckpt / "training_state").mkdir(parents=True)
        (ckpt / "training_state" / "training_step.json").write_text(json.dumps({"step": self.step}))
        (ckpt / "pretrained_model").mkdir()
        (ckpt / "pretrained_model" / "train_config.json").write_text(json.dumps({"batch_size": 2}))
        (ckpt / "pretrained_model" / "model.safetensors").write_bytes(bytes([self.step]) * 16)
        last = ckpt.parent / "last"  # re-pointed once the checkpoint is whole, as lerobot does
        if last.is_symlink():
            last.unlink()
        last.symlink_to(ckpt.name)
        stdout.write(f"step:{self.step} loss:0.5\n")
        return subprocess.CompletedProcess(cmd, self.rc)


def test_a_killed_finetune_is_checked_against_its_setting_and_resumed(tiny_root, tmp_path, monkeypatch):
    import dynagrasp_data.cache.finetune as ft

    cfg = dict(vla="act", ckpt="coarse", root=tiny_root, tasks=["base-2"], out=tmp_path, batch_size=2, steps=2,
               save_every=1)
    killed = _FakeLerobotTrain(step=1, rc=-9)
    monkeypatch.setattr(ft.subprocess, "run", killed)
    with pytest.raises(RuntimeError, match="exit -9"):
        run_finetune(FinetuneConfig(**cfg))
    dest = tmp_path / "act" / "coarse"
    assert not (dest / "pretrained_model").exists() and not (dest / "training_record.json").exists()
    setting = json.loads((dest / ft.SETTING_FILE).read_text())  # recorded before the run started
    assert "--batch_size=2" in setting["command"] and setting["datasets"][0]["name"] == "base-2"
    # another batch size is refused, and the killed run is kept
    with pytest.raises(FileExistsError, match="another setting.*batch_size"):
        run_finetune(FinetuneConfig(**{**cfg, "batch_size": 4}))
    assert (dest / "run" / "checkpoints" / "000001").is_dir()
    # the same setting with more data-loading workers (and one torch thread) resumes from step 1 through lerobot's
    # own --resume
    finish = _FakeLerobotTrain(step=2, rc=0)
    monkeypatch.setattr(ft.subprocess, "run", finish)
    lines = []
    model_dir = run_finetune(FinetuneConfig(**cfg, num_workers=2, torch_threads=1), log=lines.append)
    (cmd,) = finish.commands
    assert "--resume=true" in cmd and "--num_workers=2" in cmd
    assert finish.envs[0]["OMP_NUM_THREADS"] == finish.envs[0]["MKL_NUM_THREADS"] == "1"
    assert killed.envs[0].get("OMP_NUM_THREADS") == os.environ.get("OMP_NUM_THREADS")  # unset: torch's own count
    assert any(a.startswith("--config_path=") and "000001" in a for a in cmd)
    assert "resuming the interrupted run at step 1" in lines[0]
    record = json.loads((dest / "training_record.json").read_text())
    assert record["resumed_from_step"] == 1 and record["last_loss"] == 0.5
    assert (model_dir / "model.safetensors").read_bytes() == bytes([2]) * 16  # the step-2 model, not step 1's
    with pytest.raises(ValueError, match="num_workers"):
        FinetuneConfig(vla="act", ckpt="coarse", num_workers=-1)
    with pytest.raises(ValueError, match="torch_threads"):
        FinetuneConfig(vla="act", ckpt="coarse", torch_threads=0)


def test_finetune_diffusion_at_a_reduced_resolution_through_lerobot_train(tiny_root, tmp_path):
    """Diffusion (lerobot's ``diffusion`` extra installed with the project) trains through lerobot-train with the
    CPU knobs; the resolution lands in the checkpoint, which loads frozen and gives 10 x 7 chunks."""
    cfg = FinetuneConfig(vla="diffusion", ckpt="coarse", root=tiny_root, tasks=["base-2"], out=tmp_path, steps=2,
                         batch_size=2, resize=32, down_dims=(16, 32), sampler="ddim", inference_steps=2,
                         extra_args=["--policy.diffusion_step_embed_dim=16", "--policy.spatial_softmax_num_keypoints=8"])
    assert "--policy.resize_shape=[32,32]" in lerobot_train_command(cfg, "r", tiny_root, 2, tmp_path / "run")
    model_dir = run_finetune(cfg)
    saved = json.loads((model_dir / "config.json").read_text())
    assert saved["type"] == "diffusion" and saved["resize_shape"] == [32, 32] and saved["down_dims"] == [16, 32]
    assert saved["noise_scheduler_type"] == "DDIM" and saved["num_inference_steps"] == 2  # caching and eval sample so
    policy = LeRobotPolicy(model_dir)
    assert type(policy.policy.diffusion.noise_scheduler).__name__ == "DDIMScheduler"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("dynagrasp/base-2", root=tiny_root / "base-2")
    batch = torch.utils.data.default_collate([ds[0], ds[5]])
    chunk = policy.chunk_batch({**batch, "task": list(batch["task"])}, seed=0)
    assert chunk.shape == (2, 10, 7) and np.isfinite(chunk).all()


@pytest.mark.slow
def test_finetune_diffusion_with_a_strided_observation_history_through_lerobot_train(tiny_root, tmp_path):
    """``--obs-steps 2 --obs-stride 5`` trains lerobot-train's ``dynagrasp_diffusion`` (the plugin's type, found by
    lerobot-train itself) with the history's sampler margin; the checkpoint reads the frames 5 steps apart."""
    cfg = FinetuneConfig(vla="diffusion", ckpt="coarse", root=tiny_root, tasks=["base-2"], out=tmp_path, steps=2,
                         batch_size=2, resize=32, down_dims=(16, 32), sampler="ddim", inference_steps=2, obs_steps=2,
                         obs_stride=5,
                         extra_args=["--policy.diffusion_step_embed_dim=16", "--policy.spatial_softmax_num_keypoints=8"])
    cmd = lerobot_train_command(cfg, "r", tiny_root, 2, tmp_path / "run")
    assert {"--policy.type=dynagrasp_diffusion", "--policy.n_obs_steps=2", "--policy.obs_stride=5",
            "--policy.drop_n_last_frames=5", "--policy.horizon=16"} <= set(cmd)
    assert not {"--policy.type=diffusion", "--policy.n_obs_steps=1", "--policy.drop_n_last_frames=6"} & set(cmd)
    saved = json.loads((run_finetune(cfg) / "config.json").read_text())
    assert (saved["type"], saved["n_obs_steps"], saved["obs_stride"], saved["drop_n_last_frames"]) == (
        "dynagrasp_diffusion", 2, 5, 5)
    policy = LeRobotPolicy(tmp_path / "diffusion" / "coarse" / "pretrained_model")
    assert policy.frame_offsets == (-5, 0)


def test_cost_knobs_are_refused_where_lerobot_has_none():
    with pytest.raises(ValueError, match="not an option of 'act'.*diffusion"):
        FinetuneConfig(vla="act", ckpt="coarse", resize=96)
    with pytest.raises(ValueError, match="multiples of 8"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", down_dims=(12,))
    with pytest.raises(ValueError, match=r"\[16, 256\]"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", resize=8)
    with pytest.raises(ValueError, match="not an option of 'act'"):
        FinetuneConfig(vla="act", ckpt="coarse", sampler="ddim")
    with pytest.raises(ValueError, match="--sampler must be one of ddpm, ddim"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", sampler="euler")
    with pytest.raises(ValueError, match="--inference-steps"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", inference_steps=0)
    with pytest.raises(ValueError, match="not an option of 'act'"):
        FinetuneConfig(vla="act", ckpt="coarse", obs_stride=10)
    with pytest.raises(ValueError, match=r"--obs-steps must be in \[1, 7\]"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", obs_steps=8)
    with pytest.raises(ValueError, match="--obs-stride"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", obs_stride=0)
    with pytest.raises(ValueError, match="pass --obs-steps 2 or more"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", obs_stride=10)  # a stride with no history to space
    assert not FinetuneConfig(vla="diffusion", ckpt="coarse", obs_steps=1).history  # one frame: plain Diffusion


def test_a_resumed_finetune_reports_the_wall_time_of_every_invocation(tiny_root, tmp_path, monkeypatch):
    """A fine run spans sessions: its record sums each invocation's time up to the checkpoint the next one resumed
    from (what came after it in a killed invocation is lost work), not only the last invocation's."""
    import dynagrasp_data.cache.finetune as ft
    import dynagrasp_data.cache.train_runs as runs

    clock = iter([1000.0, 5000.0, 5500.0])  # t0 of the killed run; t0 and end of the resumed one
    monkeypatch.setattr(runs, "clock", lambda: next(clock))
    cfg = dict(vla="act", ckpt="coarse", root=tiny_root, tasks=["base-2"], out=tmp_path, batch_size=2, steps=2,
               save_every=1)
    monkeypatch.setattr(ft.subprocess, "run", _FakeLerobotTrain(step=1, rc=-9))
    with pytest.raises(RuntimeError, match="exit -9"):
        run_finetune(FinetuneConfig(**cfg))
    dest = tmp_path / "act" / "coarse"
    state = dest / "run" / "checkpoints" / "000001" / "training_state" / "training_step.json"
    os.utime(state, (3000.0, 3000.0))  # its step-1 checkpoint was saved 2,000 s in; it was killed later
    monkeypatch.setattr(ft.subprocess, "run", _FakeLerobotTrain(step=2, rc=0))
    run_finetune(FinetuneConfig(**cfg))
    record = json.loads((dest / "training_record.json").read_text())
    assert record["invocation_wall_times_s"] == [2000.0, 500.0] and record["wall_time_s"] == 2500.0
    spans = json.loads((dest / ft.SPANS_FILE).read_text())
    assert [(s["from_step"], s["to_step"]) for s in spans] == [(0, 1), (1, 2)]


def test_keep_checkpoints_thins_older_ones_while_the_run_goes_on(tiny_root, tmp_path, monkeypatch):
    """``--keep-checkpoints 1``: while lerobot-train runs, every checkpoint but the newest loses its optimiser state
    and keeps its weights; the newest stays whole, so a longer run resumes from it."""
    import subprocess
    import time

    import dynagrasp_data.cache.finetune as ft
    import dynagrasp_data.cache.train_runs as runs

    monkeypatch.setattr(runs, "THIN_EVERY_S", 0.01)
    seen = {}

    def run(cmd, stdout, stderr, env):
        fake = _FakeLerobotTrain(step=0, rc=0)
        for step in (1, 2, 3):
            fake.step = step
            fake(cmd, stdout, stderr, env)
            if step == 3:  # the run is still going: the watcher thins behind it
                for _ in range(500):
                    if not (ckpts / "000002" / "training_state").exists():
                        break
                    time.sleep(0.01)
                seen["during"] = sorted(p.parent.name for p in ckpts.glob("[0-9]*/training_state"))
        return subprocess.CompletedProcess(cmd, 0)

    dest = tmp_path / "act" / "coarse"
    ckpts = dest / "run" / "checkpoints"
    cfg = dict(vla="act", ckpt="coarse", root=tiny_root, tasks=["base-2"], out=tmp_path, batch_size=2, save_every=1,
               keep_checkpoints=1)
    monkeypatch.setattr(ft.subprocess, "run", run)
    model_dir = run_finetune(FinetuneConfig(**cfg, steps=3))
    assert seen["during"] == ["000003"]
    assert sorted(p.name for p in ckpts.iterdir()) == ["000001", "000002", "000003", "last"]
    for name in ("000001", "000002"):  # thinned: weights only
        assert not (ckpts / name / "training_state").exists()
        assert (ckpts / name / "pretrained_model" / "model.safetensors").is_file()
    assert (model_dir / "model.safetensors").read_bytes() == bytes([3]) * 16
    # a longer run resumes from the newest, whole checkpoint
    shutil.rmtree(model_dir)
    (dest / "training_record.json").unlink()
    finish = _FakeLerobotTrain(step=4, rc=0)
    monkeypatch.setattr(ft.subprocess, "run", finish)
    run_finetune(FinetuneConfig(**cfg, steps=4))
    assert any(a.startswith("--config_path=") and "000003" in a for a in finish.commands[0])
    assert [p.parent.name for p in ckpts.glob("[0-9]*/training_state")] == ["000004"]
    with pytest.raises(ValueError, match="--keep-checkpoints must be >= 1"):
        FinetuneConfig(vla="act", ckpt="coarse", keep_checkpoints=0)


def test_a_checkpoint_still_being_written_is_neither_resumed_from_nor_kept_for_it(tmp_path):
    """lerobot writes a checkpoint's training step first and re-points ``last`` once the whole checkpoint is
    written: a newer directory than ``last`` (being written, or cut short by a kill) does not count."""
    from dynagrasp_data.cache.train_runs import last_checkpoint as _last_checkpoint
    from dynagrasp_data.cache.train_runs import thin_checkpoints

    ckpts = tmp_path / "run" / "checkpoints"
    for step in (1, 2, 3):
        (ckpts / f"{step:06d}" / "training_state").mkdir(parents=True)
        (ckpts / f"{step:06d}" / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
        (ckpts / f"{step:06d}" / "pretrained_model").mkdir()
        (ckpts / f"{step:06d}" / "pretrained_model" / "train_config.json").write_text("{}")
    (ckpts / "last").symlink_to("000002")  # step 3 has its training step, not yet its optimiser state
    assert _last_checkpoint(tmp_path / "run")[0] == 2
    assert thin_checkpoints(tmp_path / "run", keep=1) == [(ckpts / "000001").resolve()]
    assert (ckpts / "000002" / "training_state").is_dir() and (ckpts / "000003" / "training_state").is_dir()
    (ckpts / "last").unlink()  # killed between lerobot's unlink and symlink: the newest is whole
    assert _last_checkpoint(tmp_path / "run")[0] == 3


def _fake_checkpoint(path: Path, **config) -> Path:
    """A LeRobot pretrained-model directory whose config.json is ``config`` (weights not read by the checks)."""
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(config))
    (path / "model.safetensors").write_bytes(b"0")
    return path


def test_init_from_takes_the_checkpoints_architecture_and_refuses_another(tmp_path):
    """``--init-from`` trains from the checkpoint's weights (lerobot's --policy.path in place of --policy.type): a
    history checkpoint's frames, stride, resolution and widths become the run's; flags that disagree are refused."""
    hist = _fake_checkpoint(tmp_path / "hist", type="dynagrasp_diffusion", n_obs_steps=2, obs_stride=10,
                            resize_shape=[64, 64], down_dims=[64, 128, 256], horizon=16)
    cfg = FinetuneConfig(vla="diffusion", ckpt="coarse", init_from=str(tmp_path / "hist"), lr=3e-4)
    assert (cfg.obs_steps, cfg.obs_stride, cfg.resize, cfg.down_dims) == (2, 10, 64, (64, 128, 256))
    cmd = lerobot_train_command(cfg, "r", "/d", 5, "/run")
    assert f"--policy.path={hist}" in cmd and not any(a.startswith("--policy.type=") for a in cmd)
    assert {"--policy.n_obs_steps=2", "--policy.obs_stride=10", "--policy.drop_n_last_frames=5",
            "--policy.resize_shape=[64,64]", "--policy.down_dims=[64,128,256]"} <= set(cmd)
    assert "--policy.n_obs_steps=1" not in cmd
    assert "--policy.use_group_norm=true" not in cmd  # the checkpoint keeps its own norm layers (BatchNorm or not)
    assert FinetuneConfig(vla="diffusion", ckpt="coarse", init_from=str(hist), resize=64).resize == 64  # agrees
    one = _fake_checkpoint(tmp_path / "one" / "pretrained_model", type="diffusion", n_obs_steps=1, resize_shape=None,
                           down_dims=[64, 128], horizon=16)
    cfg = FinetuneConfig(vla="diffusion", ckpt="fine", init_from=str(tmp_path / "one"))  # found in pretrained_model/
    assert not cfg.history and cfg.resize is None and cfg.down_dims == (64, 128)
    cmd = lerobot_train_command(cfg, "r", "/d", 5, "/run")
    assert f"--policy.path={one}" in cmd and "--policy.n_obs_steps=1" in cmd
    for bad, match in [(dict(init_from=str(hist), resize=96), "--resize 96 differs from the --init-from checkpoint's 64"),
                       (dict(init_from=str(hist), down_dims=[64, 128]), "--down-dims .* differs"),
                       (dict(init_from=str(one), obs_steps=2), "--obs-steps 2 differs .* 1"),
                       (dict(init_from=str(one), obs_steps=2, obs_stride=5), "--obs-steps 2 differs .* 1"),
                       (dict(init_from=str(one), obs_stride=5), "sees one frame .* drop the flag"),
                       (dict(init_from=str(one), resize=64), r"--resize 64 differs .* none \(256 px\)"),
                       (dict(init_from=str(hist), policy_path=str(hist)), "pass only one"),
                       (dict(init_from=str(hist), imagenet_backbone=True), "drop --imagenet-backbone"),
                       (dict(init_from=str(tmp_path)), "--init-from .* is not a LeRobot pretrained model")]:
        with pytest.raises(ValueError, match=match):
            FinetuneConfig(vla="diffusion", ckpt="coarse", **bad)
    act = _fake_checkpoint(tmp_path / "act", type="act", chunk_size=10)
    with pytest.raises(ValueError, match="is a 'act' checkpoint; diffusion trains from 'diffusion' or "
                                         "'dynagrasp_diffusion' ones"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", init_from=str(act))
    assert FinetuneConfig(vla="act", ckpt="coarse", init_from=str(act)).init_from == str(act)
    plain = _fake_checkpoint(tmp_path / "plain", type="diffusion", n_obs_steps=2, horizon=16, down_dims=[64])
    with pytest.raises(ValueError, match="'diffusion' checkpoint with n_obs_steps=2; .* as 'dynagrasp_diffusion'"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", init_from=str(plain))  # lerobot's consecutive frames
    flat = _fake_checkpoint(tmp_path / "flat", type="dynagrasp_diffusion", n_obs_steps=1, obs_stride=10, horizon=16)
    assert not FinetuneConfig(vla="diffusion", ckpt="coarse", init_from=str(flat)).history  # one frame after all
    long = _fake_checkpoint(tmp_path / "long", type="diffusion", n_obs_steps=1, horizon=64, down_dims=[64])
    with pytest.raises(ValueError, match="trained with horizon=64; finetune-base trains diffusion with horizon=16"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", init_from=str(long))
    with pytest.raises(FileNotFoundError, match="--init-from /nowhere does not exist"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", init_from="/nowhere")
    # a VLA's published base (chunk size 50) is adapted by the registry's flags, as without --init-from
    base = _fake_checkpoint(tmp_path / "smolvla_base", type="smolvla", chunk_size=50, n_obs_steps=1)
    assert FinetuneConfig(vla="smolvla", ckpt="coarse", init_from=str(base)).init_from == str(base)


def test_init_from_a_hub_id_is_checked_by_its_config(tmp_path, monkeypatch):
    """A hub id's config.json is read through huggingface_hub (the Hub or its cache) and checked as a local one's;
    one that cannot be read is a one-line error."""
    import huggingface_hub

    configs = {"someone/smolvla_dynagrasp": {"type": "smolvla", "chunk_size": 10},
               "someone/diffusion_pusht": {"type": "diffusion", "n_obs_steps": 2, "horizon": 16}}

    def download(repo_id, filename):
        if repo_id not in configs:
            raise OSError("offline")
        f = tmp_path / repo_id.replace("/", "_")
        f.write_text(json.dumps(configs[repo_id]))
        return str(f)

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", download)
    hub = FinetuneConfig(vla="smolvla", ckpt="coarse", init_from="someone/smolvla_dynagrasp")  # lerobot loads it
    cmd = lerobot_train_command(hub, "r", "/d", 5, "/run")
    assert "--policy.path=someone/smolvla_dynagrasp" in cmd and "--policy.path=lerobot/smolvla_base" not in cmd
    with pytest.raises(ValueError, match="is a 'smolvla' checkpoint; act trains from 'act' ones"):
        FinetuneConfig(vla="act", ckpt="coarse", init_from="someone/smolvla_dynagrasp")
    with pytest.raises(ValueError, match="n_obs_steps=2"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", init_from="someone/diffusion_pusht")
    with pytest.raises(ValueError, match="cannot read its config.json from the Hub .*pass its directory"):
        FinetuneConfig(vla="act", ckpt="coarse", init_from="someone/gone")


def test_a_killed_finetune_resumes_only_from_the_same_init_checkpoint(tiny_root, tmp_path, monkeypatch):
    """The start counts by the checkpoint's content: a moved copy resumes, another checkpoint is refused."""
    import dynagrasp_data.cache.finetune as ft

    a = _fake_checkpoint(tmp_path / "a", type="act", chunk_size=10)
    cfg = dict(vla="act", ckpt="coarse", root=tiny_root, tasks=["base-2"], out=tmp_path / "out", batch_size=2,
               steps=2, save_every=1)
    killed = _FakeLerobotTrain(step=1, rc=-9)
    monkeypatch.setattr(ft.subprocess, "run", killed)
    with pytest.raises(RuntimeError, match="exit -9"):
        run_finetune(FinetuneConfig(**cfg, init_from=str(a)))
    assert f"--policy.path={a}" in killed.commands[0]
    other = _fake_checkpoint(tmp_path / "b", type="act", chunk_size=10)
    (other / "model.safetensors").write_bytes(b"1")
    with pytest.raises(FileExistsError, match="another setting.*init-from"):
        run_finetune(FinetuneConfig(**cfg, init_from=str(other)))
    with pytest.raises(FileExistsError, match="another setting.*init-from"):
        run_finetune(FinetuneConfig(**cfg))  # nor from scratch
    moved = tmp_path / "moved"
    shutil.move(a, moved)
    finish = _FakeLerobotTrain(step=2, rc=0)
    monkeypatch.setattr(ft.subprocess, "run", finish)
    run_finetune(FinetuneConfig(**cfg, init_from=str(moved)))
    assert "--resume=true" in finish.commands[0]
    record = json.loads((tmp_path / "out" / "act" / "coarse" / "training_record.json").read_text())
    assert record["init_from"] == {"init_from": str(moved), "hash": checkpoint_hash(moved)}
    # a run from scratch killed before runs recorded their setting is not continued from a checkpoint either
    legacy = dict(cfg, out=tmp_path / "legacy")
    monkeypatch.setattr(ft.subprocess, "run", _FakeLerobotTrain(step=1, rc=-9))
    with pytest.raises(RuntimeError, match="exit -9"):
        run_finetune(FinetuneConfig(**legacy))
    (tmp_path / "legacy" / "act" / "coarse" / ft.SETTING_FILE).unlink()
    with pytest.raises(FileExistsError, match="another setting.*init-from"):
        run_finetune(FinetuneConfig(**legacy, init_from=str(moved)))
    inside = tmp_path / "legacy" / "act" / "coarse" / "run" / "checkpoints" / "000001" / "pretrained_model"
    (inside / "config.json").write_text(json.dumps({"type": "act", "chunk_size": 10}))
    with pytest.raises(ValueError, match="which --overwrite would delete"):
        run_finetune(FinetuneConfig(**legacy, init_from=str(inside), overwrite=True))


@pytest.mark.slow
def test_finetune_diffusion_from_another_checkpoint_through_lerobot_train(tiny_root, tmp_path):
    """A Diffusion checkpoint trained on base-2 starts a run on speed-1: the run begins from its weights (one step
    at a vanishing learning rate leaves them), with its history, and normalises with speed-1's statistics."""
    from safetensors.torch import load_file

    tiny = ["--policy.diffusion_step_embed_dim=16", "--policy.spatial_softmax_num_keypoints=8"]
    first = run_finetune(FinetuneConfig(vla="diffusion", ckpt="coarse", root=tiny_root, tasks=["base-2"],
                                        out=tmp_path / "a", steps=2, batch_size=2, resize=32, down_dims=(16, 32),
                                        sampler="ddim", inference_steps=2, obs_steps=2, obs_stride=5,
                                        extra_args=[*tiny, "--seed=7"]))  # another init than lerobot's seed 1000's
    # the tiny widths are not passed again: the checkpoint's config is the run's
    cfg = FinetuneConfig(vla="diffusion", ckpt="fine", root=tiny_root, tasks=["speed-1"], out=tmp_path / "b", steps=1,
                         batch_size=2, lr=1e-12, init_from=str(first))
    second = run_finetune(cfg)
    saved = json.loads((second / "config.json").read_text())
    assert (saved["type"], saved["n_obs_steps"], saved["obs_stride"], saved["resize_shape"]) == (
        "dynagrasp_diffusion", 2, 5, [32, 32])
    w0, w1 = load_file(first / "model.safetensors"), load_file(second / "model.safetensors")
    assert w0.keys() == w1.keys()
    assert max((w0[k].float() - w1[k].float()).abs().max().item() for k in w0) < 1e-6
    fresh = run_finetune(FinetuneConfig(vla="diffusion", ckpt="fine", root=tiny_root, tasks=["speed-1"],
                                        out=tmp_path / "c", steps=1, batch_size=2, lr=1e-12, resize=32,
                                        down_dims=(16, 32), sampler="ddim", inference_steps=2, obs_steps=2,
                                        obs_stride=5, extra_args=tiny))
    w2 = load_file(fresh / "model.safetensors")
    assert max((w0[k].float() - w2[k].float()).abs().max().item() for k in w0) > 1e-3  # from scratch: not A's

    def stats(model_dir):
        (f,) = model_dir.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")
        return load_file(f)

    s0, s1, s2 = stats(first), stats(second), stats(fresh)
    key = next(k for k in s1 if k.startswith("observation.state") and k.endswith("mean"))
    assert torch.equal(s1[key], s2[key]) and not torch.equal(s0[key], s1[key])  # speed-1's, not base-2's
    record = json.loads((tmp_path / "b" / "diffusion" / "fine" / "training_record.json").read_text())
    assert record["init_from"]["hash"] == checkpoint_hash(first)


@pytest.mark.slow
def test_finetune_diffusion_conditioned_on_the_instruction_through_lerobot_train(tiny_root, tmp_path):
    """``--instruction`` trains ``dynagrasp_diffusion`` with the datasets' instruction words as its vocabulary; from an
    unconditioned history checkpoint (``--init-from``) the run starts from its weights with the map at zero, and a
    conditioned checkpoint passes its own vocabulary on. The map learns: after training it is no longer zero."""
    from safetensors.torch import load_file

    tiny = ["--policy.diffusion_step_embed_dim=16", "--policy.spatial_softmax_num_keypoints=8"]
    knobs = dict(resize=32, down_dims=(16, 32), sampler="ddim", inference_steps=2)
    plain = run_finetune(FinetuneConfig(vla="diffusion", ckpt="coarse", root=tiny_root, tasks=["base-2"],
                                        out=tmp_path / "a", steps=2, batch_size=2, obs_steps=2, obs_stride=5,
                                        extra_args=tiny, **knobs))
    cfg = FinetuneConfig(vla="diffusion", ckpt="fine", root=tiny_root, tasks=["base-2", "speed-1"], out=tmp_path / "b",
                         steps=3, batch_size=4, lr=1e-2, init_from=str(plain), instruction=True)
    words = ["and", "ball", "basket", "green", "in", "it", "lift", "moving", "pick", "put", "red", "the", "up"]
    cmd = lerobot_train_command(cfg, "r", tiny_root, 3, tmp_path / "run", words)
    assert "--policy.instruction_vocab=" + json.dumps(words).replace(" ", "") in cmd
    cond = run_finetune(cfg)
    saved = json.loads((cond / "config.json").read_text())
    assert (saved["type"], saved["n_obs_steps"], saved["instruction_vocab"]) == ("dynagrasp_diffusion", 2, words)
    w0, w1 = load_file(plain / "model.safetensors"), load_file(cond / "model.safetensors")
    assert set(w1) - set(w0) == {"diffusion.instruction.weight"}
    assert w1["diffusion.instruction.weight"].shape[1] == len(words) and w1["diffusion.instruction.weight"].abs().max() > 0
    policy = LeRobotPolicy(cond)  # dynagrasp's loader reads it as lerobot-train wrote it
    assert policy.config.instruction_vocab == words
    again = FinetuneConfig(vla="diffusion", ckpt="fine", root=tiny_root, tasks=["speed-1"], out=tmp_path / "c",
                           steps=1, batch_size=2, init_from=str(cond))
    assert again.instruction and again.init_vocab == words  # a conditioned start stays conditioned, on its words


def test_instruction_is_refused_where_it_cannot_condition(tmp_path):
    with pytest.raises(ValueError, match="--instruction is not an option of 'act'"):
        FinetuneConfig(vla="act", ckpt="coarse", instruction=True)
    _fake_checkpoint(tmp_path / "one", type="diffusion", n_obs_steps=1, horizon=16)
    with pytest.raises(ValueError, match="--instruction: the --init-from checkpoint is a 'diffusion' one"):
        FinetuneConfig(vla="diffusion", ckpt="coarse", init_from=str(tmp_path / "one"), instruction=True)
    cfg = FinetuneConfig(vla="diffusion", ckpt="coarse", instruction=True)
    assert "--policy.type=dynagrasp_diffusion" in lerobot_train_command(cfg, "r", "/d", 5, "/run", ["red"])
    with pytest.raises(ValueError, match="no instruction words"):
        lerobot_train_command(cfg, "r", "/d", 5, "/run", [])


def test_offline_a_published_start_that_is_not_cached_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    """Offline (HF_HUB_OFFLINE=1) and not in the Hugging Face cache: one line naming the hub id, how to download it
    and the flags that replace it, exit 2, and no checkpoint directory or log left behind."""
    from typer.testing import CliRunner

    from cli.main import app

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "empty-hf-home"))
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["finetune-base", "--vla", "smolvla", "--ckpt", "coarse", "--out", "ck"])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and "'lerobot/smolvla_base' are not in the Hugging Face cache" in text
    assert "huggingface-cli download lerobot/smolvla_base" in text and "--init-from" in text and "Traceback" not in text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty-hf-home"] or not (tmp_path / "ck").exists()
