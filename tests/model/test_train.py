"""``dynagrasp train`` on tiny data: overfitting, seeded repeats, checkpoints, resume, refusals, CLI, two processes."""

import contextlib
import copy
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli.main import app
from dynagrasp_data.datasets import dataset_refs
from dynagrasp_data.features import OBS_STATE
from dynagrasp_data.model import DynaWM
from dynagrasp_data.model.data import BASE_CHUNK, VIDEO, WindowDataset, open_sources
from dynagrasp_data.model.train import STATE_FILE, TrainConfig, TrainJob, lr_factor, run_train
from dynagrasp_data.stores.chunks import ChunkStore
from tests.helpers import check_progress
from tests.model.test_data import TASK, build_tiny

runner = CliRunner()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return build_tiny(tmp_path_factory.getbasetemp() / "dynawm-tiny")


@pytest.fixture(autouse=True)
def one_thread():
    """The debug model's tiny matmuls run faster on one thread on a busy 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def config(tiny, out: Path, **kw) -> TrainConfig:
    root, store = tiny
    base = dict(vla="reactive", ckpt="coarse", root=root, cache=store, size="debug", variant="no-vision", steps=6,
                batch_size=4, warmup_steps=2, val_fraction=0.5, val_every=1000, val_samples=8, save_every=1000,
                log_every=1, num_workers=0, out=out)
    return TrainConfig(**{**base, **kw})


def records(run_dir: Path, event: str = "train") -> list[dict]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["event"] == event]


def without_timing(recs: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in recs]


def sources(tiny, val_fraction: float):
    root, store = tiny
    return open_sources(dataset_refs(root, [TASK]), store, "reactive", "coarse", val_fraction)


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    f = [lr_factor(s, warmup=10, total=110, min_ratio=0.1) for s in range(111)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0) and f[10] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(f[:10], f[1:10], strict=False))
    assert all(a > b for a, b in zip(f[10:110], f[11:111], strict=True))
    assert f[60] == pytest.approx(0.55) and f[110] == pytest.approx(0.1)


def test_overfits_a_tiny_dataset(tiny, tmp_path):
    cfg = config(tiny, tmp_path / "run", steps=400, batch_size=32, lr=1e-2, warmup_steps=10, weight_decay=0.0,
                 min_lr_ratio=0.0, val_fraction=0.0, val_every=400, val_samples=256, log_every=10)
    result = run_train(cfg)
    losses = [r["loss"] for r in records(result.run_dir)]
    assert losses[0] / losses[-1] >= 10, losses
    (val,) = records(result.run_dir, "val")
    assert val["on"] == "train" and val["samples"] == len(sources(tiny, 0.0).train)  # every training sample
    assert val["err_dynawm"] < 0.5 * val["err_base"], val  # the regenerated chunk beats the base chunk


@pytest.fixture(scope="module")
def seeded(tiny, tmp_path_factory):
    """A short run of the full model (vision included), in-process loading."""
    out = tmp_path_factory.mktemp("seeded") / "run"
    return run_train(config(tiny, out, variant="full", steps=4, val_every=4))


def test_seeded_runs_repeat_with_or_without_loader_workers(tiny, seeded, tmp_path):
    again = run_train(config(tiny, tmp_path / "again", variant="full", steps=4, val_every=4, num_workers=1))
    a, b = records(seeded.run_dir), records(again.run_dir)
    # identical losses and learning rates; the gradient norm to float32 rounding: the batch arrives in shared memory
    # from a worker and in ordinary memory without one, and the CPU kernels' vectorised reductions may then sum in
    # another order (seen under load: 1.5166003 vs 1.5166002 at step 4, with the same loss at every step)
    assert len(a) == 4
    assert [{k: v for k, v in r.items() if k != "grad_norm"} for r in without_timing(a)] == \
        [{k: v for k, v in r.items() if k != "grad_norm"} for r in without_timing(b)]
    assert [r["grad_norm"] for r in a] == pytest.approx([r["grad_norm"] for r in b], rel=1e-6)
    (va,), (vb,) = records(seeded.run_dir, "val"), records(again.run_dir, "val")  # the same weights to float32 rounding
    assert va.keys() == vb.keys() and all(va[k] == (pytest.approx(vb[k], rel=1e-5) if isinstance(vb[k], float)
                                                    else vb[k]) for k in va), \
        {k: (va[k], vb[k]) for k in va if va[k] != vb[k]}
    other = run_train(config(tiny, tmp_path / "other", variant="full", steps=4, val_every=4, seed=1))
    assert [r["loss"] for r in records(other.run_dir)] != [r["loss"] for r in a]


def test_checkpoint_round_trip_gives_identical_outputs(tiny, seeded):
    ckpt = seeded.checkpoint
    assert ckpt.name == "step-0000004" and (ckpt.parent / "last").resolve() == ckpt
    loaded = DynaWM.from_pretrained(ckpt)
    live = seeded.model.eval()
    assert live.state_dict().keys() == loaded.state_dict().keys()
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in live.state_dict().items())
    data = WindowDataset.from_sources(sources(tiny, 0.5), "val", vision=True)
    batch = torch.utils.data.default_collate(data.__getitems__([0, len(data) - 1]))
    outs = [m.generate(batch[BASE_CHUNK], batch[VIDEO], batch[OBS_STATE], generator=torch.Generator().manual_seed(7))
            for m in (live, loaded)]
    assert torch.equal(outs[0], outs[1]) and torch.isfinite(outs[0]).all()
    norm = json.loads((ckpt / "normalization.json").read_text())
    assert norm["action"]["mean"] == loaded.action_norm.mean.tolist()
    assert norm["state"]["std"] == loaded.state_norm.std.tolist()
    run = json.loads((seeded.run_dir / "run.json").read_text())
    prov = json.loads((ckpt / "provenance.json").read_text())
    assert prov["store_provenance"] == ChunkStore.open(tiny[1]).provenance and prov["split"] == run["data"]["split"]
    assert run["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert run["machine"]["torch"] == torch.__version__ and run["machine"]["cpu"]
    state = torch.load(ckpt / STATE_FILE, weights_only=True)
    assert state["step"] == 4 and state["scheduler"]["last_epoch"] == 4 and state["optimizer"]["state"]


def test_init_from_starts_at_the_checkpoint_and_is_recorded(tiny, seeded, tmp_path):
    """Fine-tuning: step 0 is the checkpoint (weights and normalisers), the recipe records its hash, a resume must
    name the same one, and a checkpoint of another size or variant is refused."""
    from dynagrasp_data.policies import checkpoint_hash

    kw = dict(variant="full", steps=3, val_every=3)
    job = TrainJob(config(tiny, tmp_path / "ft", init_from=str(seeded.run_dir), stop_after=1, **kw))
    loaded = DynaWM.from_pretrained(seeded.checkpoint)
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in job.model.state_dict().items())
    assert job.recipe["init_from"] == checkpoint_hash(seeded.checkpoint) and job.scheduler.last_epoch == 0
    events = []
    result = job.run(on_event=events.append)
    start = check_progress(events, "train")
    assert (start["done"], start["total"], start["end"]) == (0, 3, 1) and events[-1]["done"] == 1
    assert result.step == 1 and any(not torch.equal(v, loaded.state_dict()[k])
                                    for k, v in result.model.state_dict().items() if "norm" not in k)
    norm = json.loads((result.checkpoint / "normalization.json").read_text())
    assert norm["action"]["mean"] == loaded.action_norm.mean.tolist()  # kept, not refitted
    with pytest.raises(ValueError, match="init_from: run has"):
        TrainJob(config(tiny, tmp_path / "ft", resume=True, **kw))
    assert TrainJob(config(tiny, tmp_path / "ft", resume=True, init_from=str(seeded.run_dir), **kw)).step == 1
    with pytest.raises(ValueError, match="model config differs"):
        TrainJob(config(tiny, tmp_path / "other", init_from=str(seeded.run_dir), steps=3))  # no-vision


def test_resume_continues_the_step_count_lr_schedule_and_losses(tiny, tmp_path):
    kw = dict(steps=8, warmup_steps=3, val_every=4)
    straight = run_train(config(tiny, tmp_path / "straight", **kw))
    stopped = run_train(config(tiny, tmp_path / "split", stop_after=5, **kw))
    assert stopped.status == "stopped" and stopped.step == 5 and stopped.checkpoint.name == "step-0000005"
    job = TrainJob(config(tiny, tmp_path / "split", resume=True, **kw))
    assert job.step == 5 and job.scheduler.last_epoch == 5
    resumed = job.run()
    assert resumed.status == "trained" and resumed.step == 8
    a, b = records(straight.run_dir), records(resumed.run_dir)
    assert [r["step"] for r in b] == list(range(1, 9))
    assert [r["lr"] for r in a] == [r["lr"] for r in b]  # the LR at every step k, continuous vs stopped-and-resumed
    assert [r["lr"] for r in a][5] == pytest.approx(1e-4 * lr_factor(5, 3, 8, 0.1))
    assert without_timing(a) == without_timing(b)  # and the very same losses: same data order and noise
    assert records(straight.run_dir, "val") == records(resumed.run_dir, "val")
    assert run_train(config(tiny, tmp_path / "split", resume=True, **kw)).status == "up-to-date"
    with pytest.raises(ValueError, match="lr: run has 0.0001, now 0.001"):
        TrainJob(config(tiny, tmp_path / "split", resume=True, lr=1e-3, **kw))
    with pytest.raises(FileExistsError, match="--resume"):
        TrainJob(config(tiny, tmp_path / "split", **kw))
    with pytest.raises(FileNotFoundError, match="no run in .*drop --resume"):
        TrainJob(config(tiny, tmp_path / "nothing", resume=True, **kw))


def test_a_run_killed_before_its_first_checkpoint_starts_again_with_resume(tiny, tmp_path):
    kw = dict(steps=4, warmup_steps=1, val_every=4)
    straight = run_train(config(tiny, tmp_path / "straight", **kw))
    TrainJob(config(tiny, tmp_path / "early", **kw))  # run.json written, then killed: no step, no checkpoint
    with pytest.raises(FileExistsError, match="before its first checkpoint: pass --resume to start it again"):
        TrainJob(config(tiny, tmp_path / "early", **kw))
    with pytest.raises(ValueError, match="lr: run has"):
        TrainJob(config(tiny, tmp_path / "early", resume=True, lr=1e-3, **kw))
    again = run_train(config(tiny, tmp_path / "early", resume=True, **kw))
    assert again.status == "trained" and again.step == 4
    assert without_timing(records(again.run_dir)) == without_timing(records(straight.run_dir))


def test_cli_trains_and_refuses_bad_input(tiny, tmp_path):
    root, store = tiny
    args = ["train", "--vla", "reactive", "--root", str(root), "--cache", str(store), "--size", "debug",
            "--variant", "no-vision", "--steps", "3", "--batch-size", "2", "--num-workers", "0", "--val-samples", "4"]
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    assert "trained to step 3" in r.output and "base chunk" in r.output
    assert (tmp_path / "run/checkpoints/last/model.safetensors").is_file()
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "run")])
    assert r.exit_code == 2 and "--resume" in r.output
    r = runner.invoke(app, [*args, "--variant", "no-visoin"])
    assert r.exit_code == 2 and "did you mean 'no-vision'" in r.output
    r = runner.invoke(app, [*args, "--size", "smal"])
    assert r.exit_code == 2 and "did you mean 'small'" in r.output
    r = runner.invoke(app, [*args, "--vla", "act"])
    assert r.exit_code == 2 and "policy name: store has 'reactive', expected 'act'" in r.output
    r = runner.invoke(app, [*args, "--task", "base-7", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "base-7" in r.output
    r = runner.invoke(app, [*args, "--motion", "flow", "--out", str(tmp_path / "y")])
    assert r.exit_code == 2 and "motion must be one of none, diff" in r.output
    r = runner.invoke(app, [*args, "--variant", "residual", "--motion", "diff", "--out", str(tmp_path / "diff")])
    assert r.exit_code == 0, r.output
    assert "motion in the history moves the chunk" in r.output


def test_a_full_disk_is_a_clear_error_and_the_run_resumes_to_the_same_result(tiny, tmp_path, monkeypatch):
    """ENOSPC while writing the second checkpoint (and a metrics line torn by it): exit 2 with one line naming the
    fix, no traceback; after space is freed, --resume ends where an uninterrupted run does."""
    import errno

    root, store = tiny
    args = ["train", "--vla", "reactive", "--root", str(root), "--cache", str(store), "--size", "debug",
            "--variant", "no-vision", "--steps", "6", "--warmup-steps", "2", "--batch-size", "4", "--num-workers", "0",
            "--val-fraction", "0.5", "--val-samples", "8", "--val-every", "1000", "--save-every", "2", "--log-every",
            "1", "--out", str(tmp_path / "full")]
    real, saves = torch.save, []

    def full_disk(obj, path, *a, **k):
        saves.append(path)
        if len(saves) == 2:
            with open(tmp_path / "full" / "metrics.jsonl", "a") as f:
                f.write('{"event": "train", "st')  # the record being written when the disk filled
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(obj, path, *a, **k)

    monkeypatch.setattr(torch, "save", full_disk)
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    out = " ".join(r.output.split())
    assert "no space left on the device writing" in out and "--resume" in out and "Traceback" not in out
    monkeypatch.setattr(torch, "save", real)
    r = runner.invoke(app, [*args, "--resume"])
    assert r.exit_code == 0, r.output
    straight = run_train(config(tiny, tmp_path / "straight", steps=6, warmup_steps=2, save_every=2))
    assert without_timing(records(tmp_path / "full")) == without_timing(records(straight.run_dir))


def test_two_processes(tiny, tmp_path):
    root, store = tiny
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "-m", "cli.main", "train",
           "--vla", "reactive", "--root", str(root), "--cache", str(store), "--size", "debug", "--steps", "3",
           "--batch-size", "2", "--num-workers", "0", "--val-every", "3", "--val-samples", "6", "--log-every", "1",
           "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=Path(__file__).parents[2])
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    run = json.loads((out / "run.json").read_text())
    assert run["world_size"] == 2 and run["global_batch"] == 4
    train = records(out)
    assert [r["step"] for r in train] == [1, 2, 3] and all(math.isfinite(r["loss"]) for r in train)
    (val,) = records(out, "val")
    assert val["samples"] == 6 and math.isfinite(val["err_dynawm"])
    assert DynaWM.from_pretrained(out / "checkpoints/last").config.variant == "direct-start"  # the default


def test_validation_reports_each_channel_and_the_residual_starts_at_the_base(tiny, tmp_path):
    """Per-channel validation (mm, mrad, the gripper as a decision); before training the default variant's chunk
    is the base chunk, so every DynaWM figure equals the base chunk's."""
    job = TrainJob(config(tiny, tmp_path / "run", variant="residual"))
    val = job.validate()
    for k in ("err", "pos_mm", "rot_mrad", "grip_acc", "grip_switch_acc"):
        assert val[f"{k}_dynawm"] == val[f"{k}_base"], k
    assert val["pos_mm_base"] > 0.1 and 0 < val["grip_acc_base"] <= 1 and val["switch_steps"] > 0


@pytest.mark.slow
def test_closed_loop_validation_runs_on_validation_seeds_and_picks_the_best(tiny, tmp_path):
    from dynagrasp_data.eval.job import closed_loop_validation
    from dynagrasp_data.model.dynawm import find_dynawm_dir
    from dynagrasp_data.seeds import VALIDATION_SEEDS

    out = tmp_path / "run"
    with pytest.raises(ValueError, match="closed_loop_every needs a closed-loop validator"):
        run_train(config(tiny, out, variant="residual", steps=4, closed_loop_every=2))
    run_train(config(tiny, out, variant="residual", steps=4, save_every=2, closed_loop_every=2,
                     closed_loop_episodes=1, closed_loop_workers=1), closed_loop=closed_loop_validation)
    loops = records(out, "closed_loop")
    assert [r["step"] for r in loops] == [2, 4] and all(r["split"] == "val" and r["episodes"] == 1 for r in loops)
    for step in (2, 4):
        eps = [json.loads(ln) for ln in (out / "closed_loop" / f"step-{step:07d}" / "episodes.jsonl").read_text().splitlines()]
        assert {(e["arm"], e["seed"]) for e in eps} == {("base", VALIDATION_SEEDS.start), ("dynawm", VALIDATION_SEEDS.start)}
    best_step = max(loops, key=lambda r: (r["success_dynawm"], -r["step"]))["step"]
    best = (out / "checkpoints" / "best").resolve()
    assert best.name == f"step-{best_step:07d}" and find_dynawm_dir(out).resolve() == best


def test_ema_checkpoints_hold_the_moving_average_and_a_resume_continues_it(tiny, tmp_path):
    """With ``ema``, the checkpoint and the validation use the moving average of the trained weights (the recurrence
    recomputed here from the weights after every step); the training state keeps the trained weights, so a run
    stopped and resumed ends with the checkpoint of an uninterrupted one."""
    kw = dict(steps=4, ema=0.9, save_every=2, val_every=4)
    job = TrainJob(config(tiny, tmp_path / "ema", **kw))
    trained = []  # the trained weights after each step
    real = job.update

    def update(batch):
        out = real(batch)
        trained.append({k: v.detach().clone() for k, v in job.model.named_parameters()})
        return out

    job.update = update
    start = {k: v.detach().clone() for k, v in job.model.named_parameters()}
    result = job.run()
    avg = dict(start)
    for n, weights in enumerate(trained):
        d = min(0.9, (1 + n) / (10 + n))
        avg = {k: d * avg[k] + (1 - d) * weights[k] for k in avg}
    saved = DynaWM.from_pretrained(result.checkpoint).state_dict()
    for k, v in avg.items():
        torch.testing.assert_close(saved[k], v, rtol=1e-5, atol=1e-6)
    assert any(not torch.equal(saved[k], trained[-1][k]) for k in avg)  # not the trained weights
    state = torch.load(result.checkpoint / STATE_FILE, weights_only=True)
    assert all(torch.equal(state["model"][k], trained[-1][k]) for k in avg)
    (val,) = records(result.run_dir, "val")  # the validation scores the average, not the trained weights
    assert val["val_loss"] == job.validate()["val_loss"]
    run_train(config(tiny, tmp_path / "resumed", stop_after=2, **kw))
    resumed = run_train(config(tiny, tmp_path / "resumed", resume=True, **kw))
    again = DynaWM.from_pretrained(resumed.checkpoint).state_dict()
    assert all(torch.equal(again[k], saved[k]) for k in saved)
    assert [r["loss"] for r in records(resumed.run_dir)] == [r["loss"] for r in records(result.run_dir)]
    with pytest.raises(ValueError, match="ema"):
        config(tiny, tmp_path / "bad", ema=1.0)


def test_motion_is_in_the_recipe_and_the_checkpoint_and_a_resume_must_match(tiny, tmp_path):
    kw = dict(variant="residual", steps=2, warmup_steps=1, val_every=1000, motion="diff")
    done = run_train(config(tiny, tmp_path / "run", **kw))
    run = json.loads((done.run_dir / "run.json").read_text())
    assert run["recipe"]["motion"] == "diff" and DynaWM.from_pretrained(done.checkpoint).config.video.motion == "diff"
    with pytest.raises(ValueError, match="motion: run has 'diff', now 'none'"):
        TrainJob(config(tiny, tmp_path / "run", resume=True, **{**kw, "motion": "none"}))
    assert config(tiny, tmp_path / "other").motion == "none"  # the size's default: RGB
    with pytest.raises(ValueError, match="needs a variant with vision"):
        config(tiny, tmp_path / "nv", variant="no-vision", motion="diff")


def test_validation_measures_how_much_the_chunk_depends_on_the_historys_motion(tiny, tmp_path):
    from dynagrasp_data.model.train import static_history

    video = torch.arange(2 * 3 * 5, dtype=torch.uint8).view(2, 3, 5, 1, 1, 1).expand(2, 3, 5, 3, 2, 2)
    still = static_history(video)
    assert still.shape == video.shape and torch.equal(still[:, :, 0], video[:, :, -1]) and torch.equal(still[:, :, -1],
                                                                                                        video[:, :, -1])
    job = TrainJob(config(tiny, tmp_path / "run", variant="residual", steps=3, warmup_steps=1, lr=3e-2))
    assert job.validate()["motion_mm"] == 0.0  # step 0 is the base chunk, whatever the video: no dependence
    job.run()
    vals = records(job.cfg.out, "val")
    assert vals[-1]["step"] == 3 and vals[-1]["motion_mm"] > 0  # trained weights read the frames
    no_vision = TrainJob(config(tiny, tmp_path / "nv", steps=2, warmup_steps=1))
    assert no_vision.validate()["motion_mm"] is None  # no frames: nothing to vary


def test_torch_threads_sets_the_pool_and_is_recorded_not_part_of_the_recipe(tiny, tmp_path):
    done = run_train(config(tiny, tmp_path / "run", steps=2, warmup_steps=1, torch_threads=2))
    assert torch.get_num_threads() == 2
    run = json.loads((done.run_dir / "run.json").read_text())
    assert run["torch_threads"] == 2 and "torch_threads" not in run["recipe"]
    torch.set_num_threads(1)
    assert TrainJob(config(tiny, tmp_path / "run", steps=2, warmup_steps=1, resume=True)).step == 2  # resumes on 1
    with pytest.raises(ValueError, match="torch_threads must be >= 1"):
        config(tiny, tmp_path / "x", torch_threads=0)


def test_aux_target_fits_a_head_on_the_tokens_resumes_exactly_and_leaves_the_checkpoint_as_it_was(tiny, tmp_path):
    from dynagrasp_data.stores.targets import TargetsConfig, TargetStore, run_cache_targets

    root, _ = tiny
    targets = tmp_path / "target-state.zarr"
    kw = dict(variant="residual", steps=8, warmup_steps=1, val_every=4, aux_target=1.0, lr=3e-3, targets=targets)
    with pytest.raises(FileNotFoundError, match="dynagrasp cache-targets --root"):
        TrainJob(config(tiny, tmp_path / "none", **kw))
    run_cache_targets(TargetsConfig(root=root, tasks=["base-2"], out=targets))
    straight = run_train(config(tiny, tmp_path / "straight", **kw))
    train = records(straight.run_dir)
    assert all(r["aux_loss"] > 0 for r in train)
    val = records(straight.run_dir, "val")
    assert [r["step"] for r in val] == [4, 8] and set(val[-1]["aux_r2"]) == {"x", "y", "vx", "vy"}
    # the labels it fits are the store's, and its gradient reaches the head and the video encoder, scaled by the weight
    job = TrainJob(config(tiny, tmp_path / "probe", **kw))
    lab = TargetStore.open(targets).read("base-2")[:, 0]  # the first goal's, the aux labels
    batch = job.loader(0, 1).dataset.batch([0, 1])
    grads = {}
    for w in (0.0, 1.0):
        job._flow.aux_weight = w
        job._flow.zero_grad()
        job._flow(batch, torch.Generator().manual_seed(0)).backward()
        grads[w] = (job.head.proj.weight.grad.abs().sum().item(),
                    torch.cat([p.grad.flatten() for p in job.model.video_encoder.parameters() if p.grad is not None]))
    assert grads[0.0][0] == 0 < grads[1.0][0] and not torch.allclose(grads[0.0][1], grads[1.0][1])
    # DynaWM's gradient and the head's are clipped apart: the head's size never scales DynaWM's update
    clipped, real = [], job.acc.clip_grad_norm_
    def clip(params, limit):
        params = list(params)
        clipped.append({id(p) for p in params})
        return real(params, limit)

    job.acc.clip_grad_norm_ = clip
    job._flow.aux_weight = 1.0
    job.update(batch)
    assert clipped == [{id(p) for p in job.model.parameters()}, {id(p) for p in job.head.parameters()}]
    starts = [0, *torch.tensor(job.sources.refs[0].episode_lengths).cumsum(0).tolist()]
    want = np.stack([lab[starts[int(e)] + int(t)] for e, t in zip(batch["episode_index"], batch["frame_index"], strict=True)])
    assert torch.equal(batch["target_state"], torch.from_numpy(want))
    # a stopped and resumed run repeats the straight one's losses, the head's included
    run_train(config(tiny, tmp_path / "split", stop_after=5, **kw))
    assert "target_head" in torch.load(tmp_path / "split" / "checkpoints" / "last" / STATE_FILE, weights_only=True)
    resumed = run_train(config(tiny, tmp_path / "split", resume=True, **kw))
    assert without_timing(records(resumed.run_dir)) == without_timing(train)
    assert records(resumed.run_dir, "val") == val
    # the checkpoint is a DynaWM like any other (no head), and the recipe records the weight
    from safetensors import safe_open

    plain = run_train(config(tiny, tmp_path / "plain", **{**kw, "aux_target": 0.0}))
    def keys(ckpt):
        with safe_open(str(ckpt / "model.safetensors"), "pt") as f:
            return set(f.keys())

    assert keys(straight.checkpoint) == keys(plain.checkpoint) and not any("head" in k for k in keys(plain.checkpoint))
    assert "aux_loss" not in records(plain.run_dir)[0] and "aux_r2" not in records(plain.run_dir, "val")[0]
    assert train[0]["loss"] == records(plain.run_dir)[0]["loss"]  # "loss" is the flow term: same first step
    assert json.loads((straight.run_dir / "run.json").read_text())["recipe"]["aux_target"] == 1.0
    with pytest.raises(ValueError, match="aux_target: run has 1.0, now 0.5"):
        TrainJob(config(tiny, tmp_path / "split", resume=True, **{**kw, "aux_target": 0.5}))
    with pytest.raises(ValueError, match="has no vision"):
        config(tiny, tmp_path / "nv", variant="no-vision", aux_target=1.0)


def test_the_cuda_precision_path_runs_on_the_cpu_with_bf16_autocast(tiny, tmp_path):
    """``precision="bf16"``: the autocast the CUDA path takes, here on the CPU, for a few steps of a vision variant;
    the losses are finite and the run records the precision; another value is refused."""
    out = tmp_path / "bf16"
    run_train(config(tiny, out, variant="direct-start", steps=3, warmup_steps=1, precision="bf16"))
    losses = [r["loss"] for r in records(out)]
    assert len(losses) == 3 and all(np.isfinite(losses))
    assert json.loads((out / "run.json").read_text())["mixed_precision"] == "bf16"
    with pytest.raises(ValueError, match="--precision must be bf16 or no"):
        config(tiny, tmp_path / "x", precision="fp8")


def test_train_without_flags_runs_the_measured_recipe_that_the_docs_name(monkeypatch):
    """No size/step/lr flags: on a machine without CUDA, the ``cpu`` recipe behind the results page's DynaWM rows
    (1,500 steps of a 4,500-step cosine at 3e-4, warm-up 200, batch 32, frames 3 apart, ``direct-start``), which
    docs/reproduce.md trains with no flags of its own; with CUDA, the paper size."""
    from pathlib import Path

    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    cfg = TrainConfig(vla="reactive", ckpt="coarse")
    assert (cfg.size, cfg.variant, cfg.steps, cfg.schedule_steps, cfg.lr, cfg.warmup_steps, cfg.batch_size,
            cfg.frame_stride) == ("cpu", "direct-start", 1500, 4500, 3e-4, 200, 32, 3)
    assert TrainConfig(vla="reactive", steps=30).schedule_steps is None  # another step count: its own schedule
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert TrainConfig(vla="reactive").size == "paper"
    recipe = (Path(__file__).parents[2] / "docs" / "reproduce.md").read_text().split("## 6.")[1]
    commands = recipe.replace("\\\n", " ").splitlines()  # continuation lines joined
    k0 = next(c for c in commands if c.startswith("dynagrasp train") and "--out runs/direct " in c + " ")
    assert not any(flag in k0 for flag in ("--size", "--steps", "--lr", "--frame-stride", "--variant"))


@contextlib.contextmanager
def _stray_tensors_on_meta():
    """Tensors made without a device (torch's default) land on ``meta``: one that meets the CPU model's tensors is an
    error, as one left on the CPU would be beside a CUDA model."""
    torch.set_default_device("meta")
    try:
        yield
    finally:
        torch.set_default_device(None)


@pytest.mark.parametrize("variant", ["residual", "direct-start"])
def test_a_training_step_makes_every_tensor_on_the_models_device(tiny, tmp_path, variant):
    """The training step on a batch as the loop moves it (flow noise, DynaWM's loss and the target head's, backward,
    clipping, optimiser, schedule, EMA): no tensor on torch's default device. A planted one is caught. (The loader
    builds its batches in host memory, before the loop moves them.)"""
    from dynagrasp_data.stores.targets import TargetsConfig, run_cache_targets

    targets = tmp_path / "target-state.zarr"
    run_cache_targets(TargetsConfig(root=tiny[0], tasks=["base-2"], out=targets))
    job = TrainJob(config(tiny, tmp_path / variant, variant=variant, aux_target=1.0, targets=targets, ema=0.99))
    batch = job.loader(0, 1).dataset.batch([0, 1])
    batch = {k: v.to(job.acc.device) for k, v in batch.items()}  # as the training loop moves it
    with _stray_tensors_on_meta():
        for _ in range(2):  # the second step: the optimiser's and the EMA's state exist
            loss, grad_norm, _ = job.update(batch)
    assert loss.device.type == grad_norm.device.type == "cpu" and np.isfinite(loss.item())
    real = job.model.dit.forward
    job.model.dit.forward = lambda *a, **k: real(*a, **k) + torch.zeros(1)  # a tensor made on the default device
    with _stray_tensors_on_meta(), pytest.raises((RuntimeError, NotImplementedError), match="device|meta"):
        job.update(batch)


def test_a_resume_takes_the_same_base_from_another_path_and_refuses_another_checkpoint(tiny, tmp_path):
    """A run carried to another machine finds its base checkpoint elsewhere: the same checkpoint (its hash) goes on,
    another one is refused."""
    kw = dict(steps=4, val_every=4)
    run_train(config(tiny, tmp_path / "r", stop_after=2, **kw))
    run_file = tmp_path / "r" / "run.json"
    saved = json.loads(run_file.read_text())

    def with_policy(**change):
        rec = copy.deepcopy(saved)
        rec["data"]["store_provenance"]["policy"] = {**(rec["data"]["store_provenance"].get("policy") or {}), **change}
        run_file.write_text(json.dumps(rec))

    with_policy(path="/elsewhere/checkpoints/reactive/coarse")
    assert TrainJob(config(tiny, tmp_path / "r", resume=True, **kw)).step == 2
    with_policy(hash="0" * 64)
    with pytest.raises(ValueError, match="base policy changed"):
        TrainJob(config(tiny, tmp_path / "r", resume=True, **kw))
