"""Is perception the wall? The learned base's setting, trained on the task state instead of images (issue 18).

Every Diffusion base trained here from 64 px views gets 0 on Speed: it rarely grasps the moving ball. This trains
the *same* policy (``dynagrasp_diffusion``: U-Net 64/128/256, horizon 16, 2 observation steps 10 apart, the
instruction as a bag of words, DDIM 5, batch 16, lerobot's optimiser and schedule, the fine budget of 4.5 epochs)
on the robot state plus the task state, with no images: the target's x, y, vx, vy (labelled by ``cache-targets``'
replay) and the x, y of the basket it goes to (drawn at each episode's reset), ``observation.environment_state``
(:data:`~dynagrasp_data.policies.lerobot.TASK_STATE_FIELDS`; privileged: what perfect perception would give).
Evaluated closed loop (``dynagrasp eval --policy-path OUT/pretrained_model``; the simulator feeds it the task state),
it tells the two walls apart:
- it grasps and places the moving ball on Speed: the policy class and the 400 demonstrations suffice, perception (a
  from-scratch CNN at 64 px) is what fails;
- it does not: the data or the policy class is the wall, and no visual change would fix it.

Without a ResNet or video decoding a step costs milliseconds, so the loop is written here over arrays held in
memory instead of through ``lerobot-train`` (which would decode the views it does not use); it samples as
lerobot-train does (every frame but each episode's last ``drop_n_last_frames``, shuffled per epoch, observation and
action windows clamped to the episode, actions past its end padded), normalises with lerobot's processors (state,
target and action min-max, as Diffusion normalises state and action) and saves a lerobot checkpoint with them.
Resumable: a checkpoint every ``--save-every`` steps (weights, optimiser, schedule, torch's generator); a rerun
continues from the last one and ends at the same weights as an uninterrupted run.

    MUJOCO_GL=egl PYTHONPATH=. .venv/bin/python -u scripts/diag_state_base.py --root DATA --out OUT [--tasks base,speed]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from dynagrasp_data.cache.targets import TargetsConfig, TargetStore, run_cache_targets
from dynagrasp_data.datasets import dataset_refs, episode_seeds, repo_id
from dynagrasp_data.features import ACTION, ACTION_DIM, OBS_STATE, OBS_TARGET, STATE_DIM
from dynagrasp_data.policies.lerobot import TASK_STATE_FIELDS, goal_basket_xy
from dynagrasp_data.sim.env import make_env
from dynagrasp_data.sim.tasks import select_tasks

HORIZON, N_ACTION, N_OBS, STRIDE = 16, 10, 2, 10  # finetune-base's Diffusion setting (scripts/learned_base.sh)
DROP = HORIZON - N_ACTION - N_OBS + 1  # frames at each episode's end lerobot-train does not sample


def load(root: Path, tasks: list[str], cache: Path, workers: int) -> dict:
    """Every frame of the datasets: state (N, 9), task state (N, 6), action (N, 7), instruction, episode bounds."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    run_cache_targets(TargetsConfig(root=root, tasks=tasks, out=cache, workers=workers))
    store = TargetStore.open(cache / "target-state.zarr")
    refs = dataset_refs(root, tasks)
    state, target, action, text, start, end = [], [], [], [], [], []
    n = 0
    for r in refs:
        ds = LeRobotDataset(repo_id(r.name), root=r.root)
        table = ds.hf_dataset.with_format("numpy", columns=[ACTION, OBS_STATE, "task_index"])[:]
        a, s = (np.stack(table[k]) if table[k].dtype == object else table[k] for k in (ACTION, OBS_STATE))
        words = {int(i): t for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"], strict=True)}
        state.append(s.astype(np.float32))
        action.append(a.astype(np.float32))
        env = make_env(r.name, render_images=False)
        baskets = []
        for seed, length in zip(episode_seeds(Path(r.root)), r.episode_lengths, strict=True):
            env.reset(seed=seed)
            baskets.append(np.repeat(goal_basket_xy(env)[None], length, axis=0))
        env.close()
        target.append(np.concatenate([store.read(r.name), np.concatenate(baskets)], axis=1))
        text += [words[int(i)] for i in table["task_index"]]
        for length in r.episode_lengths:
            start += [n] * length
            end += [n + length] * length
            n += length
    out = {"state": np.concatenate(state), "target": np.concatenate(target), "action": np.concatenate(action),
           "text": np.array(text), "start": np.array(start), "end": np.array(end), "refs": refs}
    if not np.isfinite(out["target"]).all():
        raise SystemExit(f"the target store at {cache} has unlabelled frames: rerun cache-targets with --overwrite")
    return out


def stats(data: dict) -> dict:
    def one(x: np.ndarray) -> dict:
        return {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}

    return {OBS_STATE: one(data["state"]), OBS_TARGET: one(data["target"]), ACTION: one(data["action"])}


def batch_of(data: dict, idx: np.ndarray) -> dict:
    """lerobot-train's sample at frames ``idx``: observations at t-10, t and actions t-1 .. t+14, clamped to the
    episode; ``action_is_pad`` where a step lies past its end (or before its start)."""
    start, end = data["start"][idx, None], data["end"][idx, None]
    obs = np.clip(idx[:, None] + np.arange(1 - N_OBS, 1) * STRIDE, start, end - 1)  # (B, 2)
    want = idx[:, None] + np.arange(1 - N_OBS, 1 - N_OBS + HORIZON)  # (B, 16)
    act = np.clip(want, start, end - 1)
    return {
        OBS_STATE: torch.from_numpy(data["state"][obs]),  # (B, 2, 9)
        OBS_TARGET: torch.from_numpy(data["target"][obs]),  # (B, 2, 6)
        ACTION: torch.from_numpy(data["action"][act]),  # (B, 16, 7)
        "action_is_pad": torch.from_numpy((want < start) | (want >= end)),  # (B, 16)
        "task": list(data["text"][idx]),
    }


def make_policy(vocab: list[str], data_stats: dict):
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot_env_dynagrasp.configuration_dynagrasp_diffusion import DynagraspDiffusionConfig
    from lerobot_env_dynagrasp.modeling_dynagrasp_diffusion import DynagraspDiffusionPolicy

    cfg = DynagraspDiffusionConfig(
        input_features={OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
                        OBS_TARGET: PolicyFeature(FeatureType.ENV, (len(TASK_STATE_FIELDS),))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        n_obs_steps=N_OBS, obs_stride=STRIDE, horizon=HORIZON, n_action_steps=N_ACTION, drop_n_last_frames=DROP,
        down_dims=(64, 128, 256), noise_scheduler_type="DDIM", num_inference_steps=5, instruction_vocab=vocab,
        normalization_mapping={"VISUAL": NormalizationMode.MEAN_STD, "STATE": NormalizationMode.MIN_MAX,
                               "ENV": NormalizationMode.MIN_MAX, "ACTION": NormalizationMode.MIN_MAX},
        device="cpu", push_to_hub=False,
    )
    policy = DynagraspDiffusionPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=data_stats)
    return cfg, policy, pre, post


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, required=True, help="the datasets (dynagrasp collect --root)")
    ap.add_argument("--out", type=Path, required=True, help="run directory (OUT/pretrained_model is the checkpoint)")
    ap.add_argument("--tasks", default="base,speed")
    ap.add_argument("--epochs", type=float, default=4.5, help="the fine budget (0.5: coarse)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--save-every", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1000, help="lerobot-train's default seed")
    ap.add_argument("--workers", type=int, default=1, help="cache-targets' processes")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from lerobot_env_dynagrasp.modeling_dynagrasp_diffusion import DynagraspDiffusionPolicy  # noqa: F401 (registers)

    from dynagrasp_data.cache.finetune import instruction_vocab

    tasks = select_tasks(args.tasks)
    data = load(args.root, tasks, args.out / "cache", args.workers)
    frames = len(data["state"])
    steps = max(1, math.ceil(args.epochs * frames / args.batch_size))
    valid = np.flatnonzero(np.arange(frames) < data["end"] - DROP)  # (M,) the frames lerobot-train samples
    vocab = instruction_vocab(data["refs"])
    torch.manual_seed(args.seed)
    cfg, policy, pre, post = make_policy(vocab, stats(data))
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = cfg.get_scheduler_preset().build(optimizer, steps)
    ckpt, step = args.out / "train_state.pt", 0
    if ckpt.is_file():
        saved = torch.load(ckpt, weights_only=False)
        policy.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        torch.set_rng_state(saved["rng"])
        step = saved["step"]
        print(f"resuming at step {step} of {steps}")
    print(f"{frames} frames ({len(valid)} sampled) of {len(tasks)} tasks; {steps} steps x {args.batch_size} = "
          f"{args.epochs:g} epochs; vocabulary {len(vocab)} words")
    per_epoch = len(valid) // args.batch_size
    policy.train()
    t0, losses = time.perf_counter(), []
    while step < steps:
        epoch, k = divmod(step, per_epoch)
        order = np.random.default_rng([args.seed, epoch]).permutation(valid)  # the epoch's shuffle, from its number
        batch = pre(batch_of(data, order[k * args.batch_size:(k + 1) * args.batch_size]))
        loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.get_optimizer_preset().grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad()
        scheduler.step()
        step += 1
        losses.append(loss.item())
        if step % 200 == 0 or step == steps:
            rate = (time.perf_counter() - t0) / len(losses)
            print(f"step {step}/{steps} loss {np.mean(losses[-200:]):.4f} ({rate * 1e3:.0f} ms/step)", flush=True)
        if step % args.save_every == 0 or step == steps:
            tmp = ckpt.with_suffix(".tmp")
            torch.save({"model": policy.state_dict(), "optimizer": optimizer.state_dict(),
                        "scheduler": scheduler.state_dict(), "rng": torch.get_rng_state(), "step": step}, tmp)
            tmp.replace(ckpt)
    model = args.out / "pretrained_model"
    policy.save_pretrained(model)
    pre.save_pretrained(model)
    post.save_pretrained(model)
    (args.out / "training_record.json").write_text(json.dumps({
        "steps": steps, "epochs": args.epochs, "batch_size": args.batch_size, "frames": frames, "tasks": tasks,
        "datasets": [r.to_json() for r in data["refs"]], "last_loss": float(np.mean(losses[-200:])) if losses else None,
    }, indent=2))
    print(f"saved {model}")


if __name__ == "__main__":
    main()
