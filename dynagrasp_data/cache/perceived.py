"""``dynagrasp finetune-base --vla perceived``: train both parts of the ``perceived`` base.

:mod:`dynagrasp_data.policies.perceived` describes the base. Its two parts are trained here, one after the other,
from the recorded datasets, without ``lerobot-train``: neither reads a decoded video at training time, so a loop over
arrays held in memory costs milliseconds a step where lerobot-train would decode every view it does not use.

1. **targets**: ``cache-targets`` labels every frame with the target's x, y, vx, vy (a replay of the recording);
   each episode's basket x, y comes from its reset (the slots are drawn from the episode's seed).
2. **state policy**: lerobot's ``dynagrasp_diffusion`` class in the CPU setting of the learned base
   (:data:`STATE_POLICY`: U-Net 64/128/256, horizon 16, 2 observation steps ``lag`` apart, the instruction as a bag of
   words, DDIM 5) on the robot state plus the true task state (``observation.environment_state``; trained on the
   finite-difference velocity the base computes at inference instead, :func:`finite_velocity`, it does worse on
   validation: docs/results.md), with lerobot's
   optimiser, schedule and processors, sampled as lerobot-train samples (every frame but each episode's last
   ``drop_n_last_frames``, shuffled per epoch, windows clamped to the episode, actions past its end padded). The step
   budget is the checkpoint kind's epochs (fine 4.5, coarse 0.5) of ``--batch-size``. The checkpoint keeps the
   moving average of its weights (:data:`EMA`, Diffusion Policy's). ``--init-from`` a ``perceived`` checkpoint
   starts both parts from its weights (:func:`take_init`).
3. **frames**: ``cache-frames --size S`` (default 96 px) of the three views, decoded once.
4. **perception**: :class:`~dynagrasp_data.policies.perceived.PerceptionNet` regresses the target's and the basket's
   x, y from the cached views alone (``PERCEPTION["state_input"]``; MSE on standardised outputs, AdamW, one-cycle,
   batch 64).
   ``--perception-epochs`` (default: 8 at the fine budget, the same fraction of it at others: 1 at coarse). The last
   :data:`HELD_OUT` episodes of each dataset are held out and its error on them reported (also the finite-difference
   velocity the policy is fed).
5. **assemble**: the state policy's lerobot files plus the perception net's into ``pretrained_model/`` (its
   ``perception.json`` with ``gripper`` :data:`GRIPPER_OUTPUT` and ``basket`` :data:`BASKET_INPUT`), then
   ``training_record.json`` (written last).

Every stage resumes: the state policy from its last checkpoint (every ``--save-every`` steps, default 1,000), the
perception net from its last epoch (weights, optimiser, schedule, torch's generator; each epoch's shuffle a function
of its number), the caches from their own resume points. A rerun ends at the same weights as an uninterrupted run.
``run/setting.json``, written before the first stage, refuses a rerun with another setting or other datasets.

Run directory (``checkpoints/perceived/<ckpt>/run/``)::

    setting.json                 the datasets (fingerprints) and the setting a rerun must share
    targets/target-state.zarr    cache-targets
    state/train_state.pt         the state policy's resume point (its weights and their average);
                                 state/pretrained_model/ its lerobot checkpoint (the average)
    frames/frames-<S>px.zarr     cache-frames (deleted once the net is trained; 83 KB a frame at 96 px,
                                 held in memory while it trains: 4.0 GB for Base + Speed)
    perception/train_state.pt    the perception net's resume point (per epoch)
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from dynagrasp_data.datasets import DatasetRef, dataset_refs, episode_seeds, repo_id
from dynagrasp_data.features import ACTION, ACTION_DIM, OBS_STATE, OBS_TARGET, STATE_DIM
from dynagrasp_data.files import write_json
from dynagrasp_data.policies.perceived import (
    PERCEIVED_INDEX,
    PERCEPTION_CONFIG,
    PERCEPTION_FORMAT,
    PERCEPTION_WEIGHTS,
    Perception,
    PerceptionNet,
    check_perceived_dir,
    task_state,
)

#: the state policy's setting (the learned base's CPU setting, scripts/learned_base.sh)
STATE_POLICY = {"horizon": 16, "n_action_steps": 10, "n_obs_steps": 2, "obs_stride": 10, "down_dims": (64, 128, 256),
                "noise_scheduler_type": "DDIM"}
#: the DDIM denoising steps a chunk is sampled with (``--inference-steps``): not a training setting, so it is written
#: into the checkpoint as it is assembled. 20, not 5: more successes on validation at ~3x the cost a chunk
#: (docs/results.md)
INFERENCE_STEPS = 20
NUM_TRAIN_TIMESTEPS = 100  # lerobot Diffusion's default, which the state policy keeps: the most steps it can sample
DROP = STATE_POLICY["horizon"] - STATE_POLICY["n_action_steps"] - STATE_POLICY["n_obs_steps"] + 1
STATE_SEED = 1000  # lerobot-train's default seed
#: the exponential moving average of the state policy's weights that the checkpoint keeps (Diffusion Policy's, Chi et
#: al. 2023; lerobot's port has none): decay 1 - (1 + step) ^ -power, at most max_decay
EMA = {"power": 0.75, "max_decay": 0.9999}
#: the perception net's setting; ``state_input`` False: views only (trained on demonstrations, where the ball is
#: always at the closing gripper, a net that reads the robot state places a missed ball in the gripper)
PERCEPTION = {"keypoints": 32, "width": 32, "batch_size": 64, "lr": 1e-3, "weight_decay": 1e-4, "seed": 0,
              "state_input": False}
#: the checkpoint's gripper output (``perception.json``'s ``gripper``): the demonstrations' commands are 0 or 1, so the
#: chunks' are rounded at 0.5 (``"raw"``: as the state policy samples them)
GRIPPER_OUTPUT = "binary"
#: the basket the state policy reads (``perception.json``'s ``basket``, an inference field like the sampler's steps:
#: not part of the training setting): "held", the median of the baskets perceived at steps 0, 5, ..., 20 (once the
#: arm carries the target, the basket perceived per frame drifts or jumps to the other basket: docs/results.md)
BASKET_INPUT = "held"
FINE_PERCEPTION_EPOCHS = 8
HELD_OUT = 5  # episodes per dataset the perception net does not train on (its reported error)


@contextlib.contextmanager
def _threads(n: int):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def load_table(refs: list[DatasetRef], targets: Path) -> dict:
    """Every frame of the datasets, in order: state (N, 9), task state (N, 6) (the target store's x, y, vx, vy and
    the episode's basket x, y), action (N, 7), instruction (N,), each frame's episode bounds start/end (N,)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dynagrasp_data.policies.lerobot import goal_basket_xy
    from dynagrasp_data.sim.env import make_env
    from dynagrasp_data.stores.targets import TargetStore

    store = TargetStore.open(targets)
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
    out = {"state": np.concatenate(state), "target": np.concatenate(target).astype(np.float32),
           "action": np.concatenate(action), "text": np.array(text), "start": np.array(start), "end": np.array(end)}
    if not np.isfinite(out["target"]).all():
        raise ValueError(f"the target store {targets} has unlabelled frames: rerun with --overwrite")
    return out


# ---------------------------------------------------------------------------------------------- the state policy
def _stats(data: dict) -> dict:
    def one(x: np.ndarray) -> dict:
        return {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}

    return {OBS_STATE: one(data["state"]), OBS_TARGET: one(data["target"]), ACTION: one(data["action"])}


def finite_velocity(target: np.ndarray, start: np.ndarray, lag: int) -> np.ndarray:
    """(N, 6) task-state table with vx, vy replaced by what the base computes from its perceived positions: the
    finite difference of x, y over ``lag`` frames, the earlier frame clamped to the episode's first
    (:func:`~dynagrasp_data.policies.perceived.task_state`, with evaluation's :func:`history_frames` clamp)."""
    before = np.maximum(np.arange(len(target)) - lag, start)  # (N,)
    pos = target[:, PERCEIVED_INDEX]  # (N, 4) x, y, basket x, y
    return task_state(pos, pos[before], lag)


def state_batch(data: dict, idx: np.ndarray) -> dict:
    """lerobot-train's sample at frames ``idx``: observations at t - stride, t and actions t - 1 .. t + 14, clamped
    to the episode; ``action_is_pad`` where a step lies past its end (or before its start)."""
    n_obs, stride, horizon = STATE_POLICY["n_obs_steps"], STATE_POLICY["obs_stride"], STATE_POLICY["horizon"]
    start, end = data["start"][idx, None], data["end"][idx, None]
    obs = np.clip(idx[:, None] + np.arange(1 - n_obs, 1) * stride, start, end - 1)  # (B, 2)
    want = idx[:, None] + np.arange(1 - n_obs, 1 - n_obs + horizon)  # (B, 16)
    act = np.clip(want, start, end - 1)
    return {
        OBS_STATE: torch.from_numpy(data["state"][obs]),  # (B, 2, 9)
        OBS_TARGET: torch.from_numpy(data["target"][obs]),  # (B, 2, 6)
        ACTION: torch.from_numpy(data["action"][act]),  # (B, 16, 7)
        "action_is_pad": torch.from_numpy((want < start) | (want >= end)),  # (B, 16)
        "task": list(data["text"][idx]),
    }


def ema_decay(step: int) -> float:
    """The weight of the average so far after optimiser step ``step`` (0-based): 0 at the first, rising to
    :data:`EMA`'s max_decay (0.9992 by step 13,000)."""
    return min(EMA["max_decay"], 1.0 - (1.0 + step) ** -EMA["power"])


def make_state_policy(vocab: list[str], data_stats: dict, device: str = "cpu"):
    """(config, policy, pre-processor, post-processor) of a fresh state policy in the :data:`STATE_POLICY` setting."""
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot_env_dynagrasp.configuration_dynagrasp_diffusion import DynagraspDiffusionConfig
    from lerobot_env_dynagrasp.modeling_dynagrasp_diffusion import DynagraspDiffusionPolicy

    from dynagrasp_data.policies.lerobot import TASK_STATE_FIELDS

    cfg = DynagraspDiffusionConfig(
        input_features={OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
                        OBS_TARGET: PolicyFeature(FeatureType.ENV, (len(TASK_STATE_FIELDS),))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        drop_n_last_frames=DROP, instruction_vocab=vocab, device=device, push_to_hub=False,
        normalization_mapping={"VISUAL": NormalizationMode.MEAN_STD, "STATE": NormalizationMode.MIN_MAX,
                               "ENV": NormalizationMode.MIN_MAX, "ACTION": NormalizationMode.MIN_MAX},
        num_inference_steps=INFERENCE_STEPS, **STATE_POLICY,
    )
    policy = DynagraspDiffusionPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=data_stats)
    return cfg, policy, pre, post


def train_state_policy(data: dict, vocab: list[str], out: Path, steps: int, batch_size: int, save_every: int,
                       log=print, init: Path | None = None) -> dict:
    """Train the state policy for ``steps`` steps into ``out/pretrained_model`` (resuming ``out/train_state.pt``),
    its weights started from the ``init`` checkpoint's (normalised by this data's statistics, as lerobot-train's
    ``--policy.path`` does); returns what the training record keeps of it."""
    model = out / "pretrained_model"
    record_file = out / "record.json"
    if record_file.is_file() and (model / "model.safetensors").is_file():
        return json.loads(record_file.read_text())
    out.mkdir(parents=True, exist_ok=True)
    frames = len(data["state"])
    valid = np.flatnonzero(np.arange(frames) < data["end"] - DROP)  # (M,) the frames lerobot-train samples
    if len(valid) < 1:
        raise ValueError(f"the episodes are too short to train the state policy (each needs more than {DROP} frames)")
    torch.manual_seed(STATE_SEED)
    cfg, policy, pre, post = make_state_policy(vocab, _stats(data))
    if init is not None:
        from safetensors.torch import load_model

        load_model(policy, str(init / "model.safetensors"))  # strict: the same architecture and words
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = cfg.get_scheduler_preset().build(optimizer, steps)
    ckpt, step, spent = out / "train_state.pt", 0, 0.0
    ema = {k: v.detach().clone() for k, v in policy.state_dict().items()}  # the average the checkpoint keeps
    if ckpt.is_file():
        saved = torch.load(ckpt, weights_only=False)
        policy.load_state_dict(saved["model"])
        ema = saved["ema"]
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        torch.set_rng_state(saved["rng"])
        step, spent = saved["step"], saved.get("seconds", 0.0)
        log(f"state policy: resuming at step {step} of {steps}")
    per_epoch = max(1, len(valid) // batch_size)
    policy.train()
    t0, losses = time.perf_counter(), []
    while step < steps:
        epoch, k = divmod(step, per_epoch)
        order = np.random.default_rng([STATE_SEED, epoch]).permutation(valid)  # the epoch's shuffle, from its number
        batch = pre(state_batch(data, order[k * batch_size:(k + 1) * batch_size]))
        loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.get_optimizer_preset().grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad()
        scheduler.step()
        with torch.no_grad():
            decay = ema_decay(step)
            for k, v in policy.state_dict().items():
                if v.is_floating_point():
                    ema[k].mul_(decay).add_(v, alpha=1.0 - decay)
                else:
                    ema[k].copy_(v)
        step += 1
        losses.append(loss.item())
        if step % 200 == 0 or step == steps:
            rate = (time.perf_counter() - t0) / len(losses)
            log(f"state policy: step {step}/{steps} loss {np.mean(losses[-200:]):.4f} ({rate * 1e3:.0f} ms/step)")
        if step % save_every == 0 or step == steps:
            tmp = ckpt.with_suffix(".tmp")
            torch.save({"model": policy.state_dict(), "ema": ema, "optimizer": optimizer.state_dict(),
                        "scheduler": scheduler.state_dict(), "rng": torch.get_rng_state(), "step": step,
                        "last_loss": float(np.mean(losses[-200:])) if losses else None,
                        "seconds": spent + time.perf_counter() - t0}, tmp)
            tmp.replace(ckpt)
    final = torch.load(ckpt, weights_only=False)
    policy.load_state_dict(final["ema"])  # the checkpoint is the average (train_state.pt keeps the last weights too)
    policy.save_pretrained(model)
    pre.save_pretrained(model)
    post.save_pretrained(model)
    record = {"steps": steps, "batch_size": batch_size, "epochs": steps * batch_size / frames,
              "last_loss": final["last_loss"], "wall_time_s": round(final.get("seconds", 0.0), 1),
              "setting": {k: list(v) if isinstance(v, tuple) else v for k, v in STATE_POLICY.items()}, "ema": EMA}
    write_json(record_file, record)
    return record


# ---------------------------------------------------------------------------------------------- the perception net
def held_out_frames(refs: list[DatasetRef]) -> np.ndarray:
    """(N,) bool: the frames of the last :data:`HELD_OUT` episodes of each dataset (none of a dataset with fewer
    than 2 x HELD_OUT episodes: all of its episodes train)."""
    held = []
    for r in refs:
        last = HELD_OUT if len(r.episode_lengths) >= 2 * HELD_OUT else 0
        for e, length in enumerate(r.episode_lengths):
            held.append(np.full(length, e >= len(r.episode_lengths) - last))
    return np.concatenate(held)


def train_perception(data: dict, refs: list[DatasetRef], frames_store: Path, out: Path, epochs: int,
                     log=print, init: Path | None = None) -> tuple[Perception, dict]:
    """Train the perception net ``epochs`` epochs on the cached views (resuming ``out/train_state.pt`` at its last
    epoch), its weights started from the ``init`` checkpoint's (standardised by this data, as the state policy is
    normalised); returns it and what the training record keeps of it (the held-out errors after every epoch)."""
    from dynagrasp_data.stores.frames import FrameStore

    store = FrameStore.open(frames_store)
    size = store.size
    frames = np.concatenate([store.read(r.name, slice(None)) for r in refs])  # (N, V, 3, S, S) uint8
    y = data["target"][:, PERCEIVED_INDEX]  # (N, 4)
    held = held_out_frames(refs)
    train_idx, val_idx = np.flatnonzero(~held), np.flatnonzero(held)
    mean, std = y[train_idx].mean(0), y[train_idx].std(0) + 1e-6
    s_mean, s_std = data["state"].mean(0), data["state"].std(0) + 1e-6
    config = {"format": PERCEPTION_FORMAT, "size": int(size), "keypoints": PERCEPTION["keypoints"],
              "width": PERCEPTION["width"], "lag": STATE_POLICY["obs_stride"], "mean": mean.tolist(),
              "std": std.tolist(), "state_mean": s_mean.tolist(), "state_std": s_std.tolist(),
              "state_input": PERCEPTION["state_input"]}
    log(f"perception: {len(y)} frames, {len(train_idx)} train / {len(val_idx)} held out; views {frames.shape[1:]} "
        f"uint8 ({frames.nbytes / 2**30:.1f} GiB)")
    bs = PERCEPTION["batch_size"]
    torch.manual_seed(PERCEPTION["seed"])
    net = PerceptionNet(PERCEPTION["keypoints"], PERCEPTION["width"], state_input=PERCEPTION["state_input"])
    if init is not None:
        from safetensors.torch import load_file

        net.load_state_dict(load_file(str(init / PERCEPTION_WEIGHTS)))
    steps_per_epoch = max(1, len(train_idx) // bs)
    opt = torch.optim.AdamW(net.parameters(), lr=PERCEPTION["lr"], weight_decay=PERCEPTION["weight_decay"])
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, PERCEPTION["lr"], total_steps=epochs * steps_per_epoch)
    ckpt, epoch, history = out / "train_state.pt", 0, []
    out.mkdir(parents=True, exist_ok=True)
    if ckpt.is_file():
        saved = torch.load(ckpt, weights_only=False)
        net.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        torch.set_rng_state(saved["rng"])
        epoch, history = saved["epoch"], saved["history"]
        log(f"perception: resuming after epoch {epoch} of {epochs}")

    def batch(idx):
        return (torch.from_numpy(frames[idx]), torch.from_numpy((data["state"][idx] - s_mean) / s_std),
                torch.from_numpy((y[idx] - mean) / std))

    def predict(idx: np.ndarray) -> np.ndarray:  # (M, 4) metres
        net.eval()
        with torch.no_grad():
            pred = np.concatenate([net(*batch(idx[a:a + 256])[:2]).numpy() for a in range(0, len(idx), 256)])
        net.train()
        return pred * std + mean

    def held_out_mm() -> dict | None:
        if not len(val_idx):
            return None
        err = np.abs(predict(val_idx) - y[val_idx])
        target, basket = np.hypot(err[:, 0], err[:, 1]) * 1e3, np.hypot(err[:, 2], err[:, 3]) * 1e3
        return {"target_median": float(np.median(target)), "target_p90": float(np.percentile(target, 90)),
                "basket_median": float(np.median(basket))}

    while epoch < epochs:
        t0 = time.perf_counter()
        order = np.random.default_rng([PERCEPTION["seed"], epoch]).permutation(train_idx)
        losses = []
        for k in range(steps_per_epoch):
            v, s, target = batch(np.sort(order[k * bs:(k + 1) * bs]))
            loss = torch.nn.functional.mse_loss(net(v, s), target)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
            if k % 100 == 99:
                log(f"perception: epoch {epoch + 1} step {k + 1}/{steps_per_epoch} loss {np.mean(losses[-100:]):.4f} "
                    f"({(time.perf_counter() - t0) / (k + 1):.2f} s/step)")
        epoch += 1
        e = held_out_mm()
        history.append({"epoch": epoch, "loss": float(np.mean(losses)), "held_out_mm": e,
                        "seconds": round(time.perf_counter() - t0, 1)})
        log(f"perception: epoch {epoch}/{epochs} loss {np.mean(losses):.4f}"
            + (f"; held out: target {e['target_median']:.1f} mm median, {e['target_p90']:.1f} mm 90th percentile, "
               f"basket {e['basket_median']:.1f} mm median" if e else "") + f" ({time.perf_counter() - t0:.0f} s)")
        tmp = ckpt.with_suffix(".tmp")
        torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "rng": torch.get_rng_state(), "epoch": epoch, "history": history}, tmp)
        tmp.replace(ckpt)
    record = {"epochs": epochs, "size": int(size), "batch_size": bs, "history": history, "velocity_mm_s": None}
    if len(val_idx):  # the velocity the policy is fed: the finite difference of the perceived position over lag
        lag = config["lag"]
        pred = predict(val_idx)
        at = {int(f): k for k, f in enumerate(val_idx)}
        pairs = [(at[f], at[f - lag]) for f in val_idx if f - lag in at and data["start"][f] <= f - lag]
        if pairs:
            now, before = np.array(pairs).T
            fed = task_state(pred[now], pred[before], lag)[:, 2:4]  # (M, 2)
            labelled = finite_velocity(data["target"], data["start"], lag)[val_idx[now], 2:4]  # of the true positions
            true_err = np.hypot(*(fed - data["target"][val_idx[now], 2:4]).T) * 1e3
            fd_err = np.hypot(*(fed - labelled).T) * 1e3
            record["velocity_mm_s"] = {"error_median": float(np.median(true_err)),  # vs the true velocity
                                       "error_p90": float(np.percentile(true_err, 90)),
                                       "vs_labelled_median": float(np.median(fd_err)),  # perception's share
                                       "vs_labelled_p90": float(np.percentile(fd_err, 90))}
    return Perception(net, config), record


# ---------------------------------------------------------------------------------------------- the command
def take_init(cfg) -> Path:
    """``--init-from DIR``: DIR must be a ``perceived`` checkpoint of this module's setting (the state policy's
    architecture, the perception net's); its instruction words are kept (``cfg.init_vocab``: a started policy
    computes what it did) and its input size taken (another ``--resize`` is refused). Returns its directory."""
    from dynagrasp_data.policies import check_policy_path

    src = check_perceived_dir(check_policy_path(cfg.init_from, flag="--init-from"), cfg.init_from, "--init-from")
    saved = json.loads((src / "config.json").read_text())
    want = {"type": "dynagrasp_diffusion", **{k: list(v) if isinstance(v, tuple) else v for k, v in STATE_POLICY.items()}}
    differ = [f"{k}={saved.get(k)}" for k, v in want.items() if saved.get(k) != v]
    perception = json.loads((src / PERCEPTION_CONFIG).read_text())
    want_p = {"format": PERCEPTION_FORMAT, "keypoints": PERCEPTION["keypoints"], "width": PERCEPTION["width"],
              "lag": STATE_POLICY["obs_stride"], "state_input": PERCEPTION["state_input"]}
    perception.setdefault("state_input", True)
    differ += [f"perception {k}={perception.get(k)}" for k, v in want_p.items() if perception.get(k) != v]
    if differ:
        raise ValueError(f"--init-from {cfg.init_from} is a perceived checkpoint of another setting ({', '.join(differ)}); "
                         "start from one `finetune-base --vla perceived` made")
    if cfg.resize is not None and cfg.resize != perception["size"]:
        raise ValueError(f"--resize {cfg.resize} differs from the --init-from checkpoint's {perception['size']} px "
                         "(its perception net's input): drop the flag")
    cfg.resize = int(perception["size"])
    cfg.init_vocab = list(saved.get("instruction_vocab") or [])
    return src


def perception_epochs(cfg) -> int:
    """``--perception-epochs``, or the fine budget's 8 scaled by the checkpoint's fraction of it (coarse: 1)."""
    from dynagrasp_data.policies import POLICIES

    if cfg.perception_epochs is not None:
        return cfg.perception_epochs
    return max(1, round(FINE_PERCEPTION_EPOCHS * cfg.budget_epochs / POLICIES.get(cfg.vla).fine_epochs))


def run_perceived_finetune(cfg, dest: Path, log=print) -> Path:
    """Train both parts of a ``perceived`` checkpoint into ``dest`` (a ``FinetuneConfig`` run, ``dest`` its
    ``checkpoints/perceived/<ckpt>/``, made and cleared by the caller); return its ``pretrained_model``."""
    from dynagrasp_data.cache.finetune import _content, instruction_vocab
    from dynagrasp_data.sim.tasks import select_tasks
    from dynagrasp_data.stores.frames import FramesConfig, run_cache_frames
    from dynagrasp_data.stores.targets import TargetsConfig, run_cache_targets

    t0 = time.time()
    tasks = cfg.tasks or select_tasks("all")
    refs = dataset_refs(cfg.root, tasks)
    frames = sum(r.frames for r in refs)
    steps = cfg.steps or max(1, math.ceil(cfg.budget_epochs * frames / cfg.batch_size))
    epochs = perception_epochs(cfg)
    size = cfg.resize or 96
    sample_steps = cfg.inference_steps or INFERENCE_STEPS
    if sample_steps > NUM_TRAIN_TIMESTEPS:
        raise ValueError(f"--inference-steps {sample_steps} exceeds the state policy's {NUM_TRAIN_TIMESTEPS} training "
                         f"timesteps: pass at most {NUM_TRAIN_TIMESTEPS}")
    init = cfg.init_record()  # None, or the checkpoint both parts start from and its hash
    start = take_init(cfg) if init else None  # its pretrained_model directory (checked again: it may have changed)
    run = dest / "run"
    setting = {"datasets": [_content(r) for r in refs], "state_policy": {**STATE_POLICY, "down_dims": [64, 128, 256],
               "steps": steps, "batch_size": cfg.batch_size, "seed": STATE_SEED, "ema": EMA},
               "perception": {**PERCEPTION, "epochs": epochs, "size": size, "held_out": HELD_OUT},
               "init_from": init["hash"] if init else None, "gripper": GRIPPER_OUTPUT}
    setting_file = run / "setting.json"
    if setting_file.is_file():
        before = json.loads(setting_file.read_text())
        before.get("perception", {}).setdefault("state_input", True)  # runs from before the fields: they read the
        before.setdefault("gripper", "raw")  # state and output the raw gripper command
        before.get("state_policy", {}).pop("num_inference_steps", None)  # a sampling field, not a training one
        if before != json.loads(json.dumps(setting)):
            raise ValueError(f"{run} holds a run of another setting or other datasets; pass --overwrite to start over")
    run.mkdir(parents=True, exist_ok=True)
    write_json(setting_file, setting)
    cores = len(os.sched_getaffinity(0))
    workers = max(1, min(len(refs), cores))  # cache-targets' and cache-frames' processes
    threads = cfg.torch_threads or cores  # the perception net's
    wall = {}

    log(f"perceived: labelling the target's state in {frames} frames (cache-targets)")
    t = time.time()
    targets = run_cache_targets(TargetsConfig(root=cfg.root, tasks=tasks, out=run / "targets", workers=workers)).store
    data = load_table(refs, targets)
    wall["targets_s"] = round(time.time() - t, 1)

    log(f"perceived: the state policy, {steps} steps x batch {cfg.batch_size} = {steps * cfg.batch_size / frames:.2f} "
        f"epochs of {frames} frames ({len(tasks)} tasks)")
    t = time.time()
    with _threads(1):  # milliseconds a step: more threads only add their overhead
        state = train_state_policy(data, cfg.init_vocab if init else instruction_vocab(refs), run / "state",
                                   steps, cfg.batch_size, cfg.save_every or 1000, log, init=start)
    wall["state_policy_s"] = round(time.time() - t, 1)

    perc_dir = run / "perception"
    frames_path = run / "frames" / f"frames-{size}px.zarr"
    if not (perc_dir / "done.json").is_file():
        log(f"perceived: the views at {size} px (cache-frames)")
        t = time.time()
        run_cache_frames(FramesConfig(size=size, root=cfg.root, tasks=tasks, out=frames_path, workers=workers))
        wall["frames_s"] = round(time.time() - t, 1)
        log(f"perceived: the perception net, {epochs} epochs")
        t = time.time()
        with _threads(threads):
            perception, perc_record = train_perception(data, refs, frames_path, perc_dir, epochs, log, init=start)
        wall["perception_s"] = round(time.time() - t, 1)
        write_json(perc_dir / "done.json", {"record": perc_record, "wall": wall, "config": perception.config})
    if frames_path.exists():
        shutil.rmtree(frames_path)  # the net is trained: the views are not read again
    done = json.loads((perc_dir / "done.json").read_text())
    model_dir, tmp = dest / "pretrained_model", dest / ".pretrained_model.tmp"
    if not model_dir.exists():  # both parts into one directory, which appears whole or not at all
        if tmp.exists():
            shutil.rmtree(tmp)
        shutil.copytree(run / "state" / "pretrained_model", tmp)
        config = json.loads((tmp / "config.json").read_text())
        config["num_inference_steps"] = sample_steps  # how caching and evaluation sample it
        write_json(tmp / "config.json", config, indent=4)  # as lerobot writes it
        net = PerceptionNet(done["config"]["keypoints"], done["config"]["width"],
                            state_input=done["config"].get("state_input", True))
        net.load_state_dict(torch.load(perc_dir / "train_state.pt", weights_only=False)["model"])
        Perception(net, {**done["config"], "gripper": GRIPPER_OUTPUT, "basket": BASKET_INPUT}).save(tmp)
        tmp.replace(model_dir)
    from dynagrasp_data.policies import checkpoint_hash

    record = {"vla": cfg.vla, "ckpt": cfg.ckpt, "steps": steps, "batch_size": cfg.batch_size,
              "epochs": steps * cfg.batch_size / frames, "budget_epochs": cfg.budget_epochs, "frames": frames,
              "datasets": [r.to_json() for r in refs], "device": "cpu", "state_policy": state,
              "perception": done["record"], "stage_wall_s": {**wall, **done["wall"]},
              "inference_steps": sample_steps,
              "perception_threads": threads,  # a rerun at another count may round its reductions differently
              "wall_time_s_this_invocation": round(time.time() - t0, 1), "last_loss": state["last_loss"],
              "hash": checkpoint_hash(model_dir), "init_from": init}
    write_json(dest / "training_record.json", record)
    return model_dir
