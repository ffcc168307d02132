"""``dynagrasp finetune-base --vla perceived``: train both parts of the ``perceived`` base.

:mod:`dynagrasp_data.policies.perceived` describes the base. Its two parts are trained here, one after the other,
from the recorded datasets, without ``lerobot-train``: neither reads a decoded video at training time, so a loop over
arrays held in memory costs milliseconds a step where lerobot-train would decode every view it does not use.

1. **targets**: ``cache-targets`` labels every frame with each goal object's x, y, vx, vy and placed flag and each
   episode with each goal's basket x, y (a replay of the recording).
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
3. **frames**: ``cache-frames --size S --compression zstd`` (default 96 px) of the three views, decoded once; the
   zstd layout (~5x smaller on disk) because the net reads it once, at its start.
4. **perception**: :class:`~dynagrasp_data.policies.perceived.PerceptionNet` learns each goal slot's object and
   basket x, y, its placed flag and whether the instruction has it, from the cached views and the instruction
   (``PERCEPTION["state_input"]`` False: not the robot state; :func:`perception_loss`, AdamW, one-cycle, batch 64),
   on every ``PERCEPTION["frame_stride"]``-th frame of each episode (5: frames 167 ms apart, which divides the
   policy's lag of 10; DynaGrasp-1600's 279k frames at 96 px would be 23 GB held in memory, a fifth of them 4.6).
   ``--perception-epochs`` (default: 8 at the fine budget, the same fraction of it at others: 1 at coarse). The last
   :data:`HELD_OUT` episodes of each dataset are held out and its errors on them reported (of the goal its flags
   choose, how often that is the true goal, and the finite-difference velocity the policy is fed).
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
    frames/frames-<S>px.zarr     cache-frames, zstd (deleted once the net is trained; 83 KB a frame at 96 px
                                 held in memory while it trains, a fifth of the frames)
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

from dynagrasp_data.datasets import DatasetRef, dataset_refs, repo_id
from dynagrasp_data.features import ACTION, ACTION_DIM, OBS_STATE, OBS_TARGET, STATE_DIM
from dynagrasp_data.files import write_json
from dynagrasp_data.policies.perceived import (
    PERCEIVED_INDEX,
    PERCEPTION_CONFIG,
    PERCEPTION_FORMAT,
    PERCEPTION_WEIGHTS,
    Percept,
    Perception,
    PerceptionNet,
    check_perceived_dir,
    chosen_goals,
    task_state,
)
from dynagrasp_data.stores.targets import MAX_GOALS

#: the state policy's setting (the CPU setting of lerobot's Diffusion Policy on the task state)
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
              "state_input": False, "goals": MAX_GOALS, "frame_stride": 5}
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
    """Every frame of the datasets, in order: state (N, 9), task state (N, 6) of the goal being worked on (the first
    not placed, :func:`~dynagrasp_data.sim.success.current_goals`: the target store's x, y, vx, vy and the episode's
    basket x, y of that goal), action (N, 7), instruction (N,), each frame's episode bounds start/end (N,); and each
    goal slot's labels, the perception net's: ``slots`` (N, G, 4) object x, y and basket x, y, ``placed`` and
    ``present`` (N, G) bool."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dynagrasp_data.sim.success import current_goals
    from dynagrasp_data.stores.targets import MAX_GOALS, TargetStore

    store = TargetStore.open(targets)
    store.check(refs)
    state, target, action, text, start, end, slots, placed, present = [], [], [], [], [], [], [], [], []
    n = 0
    for r in refs:
        ds = LeRobotDataset(repo_id(r.name), root=r.root)
        table = ds.hf_dataset.with_format("numpy", columns=[ACTION, OBS_STATE, "task_index"])[:]
        a, s = (np.stack(table[k]) if table[k].dtype == object else table[k] for k in (ACTION, OBS_STATE))
        words = {int(i): t for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"], strict=True)}
        state.append(s.astype(np.float32))
        action.append(a.astype(np.float32))
        episode = np.repeat(np.arange(len(r.episode_lengths)), r.episode_lengths)  # (F,)
        obj, done, goals = store.read(r.name), store.placed(r.name), store.goals(r.name)  # (F, G, 4), (F, G)
        basket = store.baskets(r.name)[episode]  # (F, G, 2)
        k = current_goals(done, goals)  # (F,)
        f = np.arange(len(k))
        target.append(np.concatenate([obj[f, k], basket[f, k]], axis=1))
        slots.append(np.concatenate([obj[..., :2], basket], axis=2))
        placed.append(done)
        present.append(np.broadcast_to(np.arange(MAX_GOALS) < goals, done.shape))
        text += [words[int(i)] for i in table["task_index"]]
        for length in r.episode_lengths:
            start += [n] * length
            end += [n + length] * length
            n += length
    out = {"state": np.concatenate(state), "target": np.concatenate(target).astype(np.float32),
           "action": np.concatenate(action), "text": np.array(text), "start": np.array(start), "end": np.array(end),
           "slots": np.concatenate(slots).astype(np.float32), "placed": np.concatenate(placed),
           "present": np.concatenate(present)}
    if not np.isfinite(out["target"]).all() or not np.isfinite(out["slots"][out["present"]]).all():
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


def perception_frames(refs: list[DatasetRef], stride: int) -> np.ndarray:
    """(M,) the global frame indices (over ``refs`` in order) the perception net trains and is checked on: every
    ``stride``-th frame of each episode, its first included."""
    picked, n = [], 0
    for r in refs:
        for length in r.episode_lengths:
            picked.append(n + np.arange(0, length, stride))
            n += length
    return np.concatenate(picked) if picked else np.zeros(0, np.int64)


def read_views(refs: list[DatasetRef], store, idx: np.ndarray, block: int = 4096) -> np.ndarray:
    """(M, V, 3, S, S) uint8: the cached views of the global frames ``idx`` (sorted), read a block at a time so
    that only the picked frames are held."""
    out, first = [], 0
    for r in refs:
        mine = idx[(idx >= first) & (idx < first + r.frames)] - first
        for lo in range(0, len(mine), block):
            out.append(store.read(r.name, mine[lo: lo + block]))
        first += r.frames
    return np.concatenate(out)


def perception_loss(net: PerceptionNet, out: torch.Tensor, y: torch.Tensor, placed: torch.Tensor,
                    present: torch.Tensor) -> torch.Tensor:
    """MSE of the standardised positions of the goals the instruction has, plus the binary cross-entropies of the
    placed flags (of those goals) and of the present flags (of every slot)."""
    pos, placed_logit, present_logit = net.split(out)
    mask = present.float()  # (B, G)
    err = torch.where(present[..., None], pos - y, 0.0)  # the absent slots' labels are NaN
    mse = (err ** 2).mean(-1).sum() / mask.sum().clamp(min=1)
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    placed_loss = (bce(placed_logit, placed.float(), reduction="none") * mask).sum() / mask.sum().clamp(min=1)
    return mse + placed_loss + bce(present_logit, present.float())


def train_perception(data: dict, refs: list[DatasetRef], frames_store: Path, out: Path, epochs: int, vocab: list[str],
                     log=print, init: Path | None = None) -> tuple[Perception, dict]:
    """Train the perception net ``epochs`` epochs on the cached views of every :data:`PERCEPTION` ``frame_stride``-th
    frame (resuming ``out/train_state.pt`` at its last epoch), its weights started from the ``init`` checkpoint's
    (standardised by this data, as the state policy is normalised); returns it and what the training record keeps of
    it (the held-out errors after every epoch)."""
    from lerobot_env_dynagrasp.modeling_dynagrasp_diffusion import bag_of_words

    from dynagrasp_data.stores.frames import FrameStore

    store = FrameStore.open(frames_store)
    size = store.size
    idx = perception_frames(refs, PERCEPTION["frame_stride"])  # (M,) global frames
    frames = read_views(refs, store, idx)  # (M, V, 3, S, S) uint8
    y, placed, present = data["slots"][idx], data["placed"][idx], data["present"][idx]  # (M, G, 4), (M, G), (M, G)
    state = data["state"][idx]
    texts = sorted(set(data["text"][idx]))
    words = bag_of_words(texts, vocab).numpy()[np.searchsorted(texts, data["text"][idx])]  # (M, W)
    held = held_out_frames(refs)[idx]
    train_idx, val_idx = np.flatnonzero(~held), np.flatnonzero(held)
    valid = y[train_idx][present[train_idx]]  # (n, 4) every present slot's labels
    mean, std = valid.mean(0), valid.std(0) + 1e-6
    s_mean, s_std = data["state"].mean(0), data["state"].std(0) + 1e-6
    config = {"format": PERCEPTION_FORMAT, "size": int(size), "keypoints": PERCEPTION["keypoints"],
              "width": PERCEPTION["width"], "goals": PERCEPTION["goals"], "vocab": list(vocab),
              "lag": STATE_POLICY["obs_stride"], "mean": mean.tolist(), "std": std.tolist(),
              "state_mean": s_mean.tolist(), "state_std": s_std.tolist(), "state_input": PERCEPTION["state_input"]}
    log(f"perception: {len(idx)} frames (every {PERCEPTION['frame_stride']}), {len(train_idx)} train / {len(val_idx)} "
        f"held out; views {frames.shape[1:]} uint8 ({frames.nbytes / 2**30:.1f} GiB)")
    bs = PERCEPTION["batch_size"]
    torch.manual_seed(PERCEPTION["seed"])
    net = Perception.make_net(config)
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

    def inputs(i):
        return (torch.from_numpy(frames[i]), torch.from_numpy((state[i] - s_mean) / s_std), torch.from_numpy(words[i]))

    def predict(i: np.ndarray) -> Percept:  # of the held-out frames i, in metres
        net.eval()
        with torch.no_grad():
            parts = [net.split(net(*inputs(i[a:a + 256]))) for a in range(0, len(i), 256)]
        net.train()
        pos = torch.cat([p[0] for p in parts]).numpy() * std + mean
        return Percept(pos, torch.cat([p[1] for p in parts]).numpy() > 0, torch.cat([p[2] for p in parts]).numpy() > 0)

    def held_out(seen: Percept) -> dict:
        """The errors that reach the state policy: of the goal the perceived flags choose, against the true goal's
        labels (a wrong choice counts as its distance), and how often the choice is the true goal."""
        truth = data["target"][idx[val_idx]]  # (n, 6) the goal being worked on
        k = chosen_goals(seen.placed, seen.present)
        picked = seen.pos[np.arange(len(k)), k]  # (n, 4)
        target = np.hypot(*(picked[:, :2] - truth[:, :2]).T) * 1e3
        basket = np.hypot(*(picked[:, 2:] - truth[:, 4:]).T) * 1e3
        true_k = chosen_goals(placed[val_idx], present[val_idx])
        multi = present[val_idx].sum(1) > 1
        return {"target_median": float(np.median(target)), "target_p90": float(np.percentile(target, 90)),
                "basket_median": float(np.median(basket)), "goal_accuracy": float(np.mean(k == true_k)),
                "goal_accuracy_multi": float(np.mean(k[multi] == true_k[multi])) if multi.any() else None}

    while epoch < epochs:
        t0 = time.perf_counter()
        order = np.random.default_rng([PERCEPTION["seed"], epoch]).permutation(train_idx)
        losses = []
        for k in range(steps_per_epoch):
            i = np.sort(order[k * bs:(k + 1) * bs])
            loss = perception_loss(net, net(*inputs(i)), torch.from_numpy((y[i] - mean) / std),
                                   torch.from_numpy(placed[i]), torch.from_numpy(present[i]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
            if k % 100 == 99:
                log(f"perception: epoch {epoch + 1} step {k + 1}/{steps_per_epoch} loss {np.mean(losses[-100:]):.4f} "
                    f"({(time.perf_counter() - t0) / (k + 1):.2f} s/step)")
        epoch += 1
        e = held_out(predict(val_idx)) if len(val_idx) else None
        history.append({"epoch": epoch, "loss": float(np.mean(losses)), "held_out_mm": e,
                        "seconds": round(time.perf_counter() - t0, 1)})
        log(f"perception: epoch {epoch}/{epochs} loss {np.mean(losses):.4f}"
            + (f"; held out: target {e['target_median']:.1f} mm median, {e['target_p90']:.1f} mm 90th percentile, "
               f"basket {e['basket_median']:.1f} mm median, goal chosen right {e['goal_accuracy']:.3f}" if e else "")
            + f" ({time.perf_counter() - t0:.0f} s)")
        tmp = ckpt.with_suffix(".tmp")
        torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "rng": torch.get_rng_state(), "epoch": epoch, "history": history}, tmp)
        tmp.replace(ckpt)
    record = {"epochs": epochs, "size": int(size), "batch_size": bs, "frame_stride": PERCEPTION["frame_stride"],
              "history": history, "velocity_mm_s": None}
    lag = config["lag"]
    if len(val_idx) and lag % PERCEPTION["frame_stride"] == 0:
        # the velocity the policy is fed: the finite difference over lag of the perceived position of the true goal
        seen = predict(val_idx)
        frame = idx[val_idx]
        at = {int(f): j for j, f in enumerate(frame)}
        pairs = [(j, at[f - lag]) for j, f in enumerate(frame) if f - lag in at and data["start"][f] <= f - lag]
        if pairs:
            now, before = np.array(pairs).T
            k = chosen_goals(placed[val_idx][now], present[val_idx][now])
            fed = task_state(seen.pos[now, k], seen.pos[before, k], lag)[:, 2:4]  # (n, 2)
            labelled = finite_velocity(data["target"], data["start"], lag)[frame[now], 2:4]  # of the true positions
            true_err = np.hypot(*(fed - data["target"][frame[now], 2:4]).T) * 1e3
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
              "goals": PERCEPTION["goals"], "lag": STATE_POLICY["obs_stride"], "state_input": PERCEPTION["state_input"]}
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
    if list(perception.get("vocab") or []) != cfg.init_vocab:
        raise ValueError(f"--init-from {cfg.init_from}: its perception net and state policy read different instruction "
                         "words; start from one `finetune-base --vla perceived` made")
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

    vocab = cfg.init_vocab if init else instruction_vocab(refs)  # both parts read the instruction's words
    log(f"perceived: the state policy, {steps} steps x batch {cfg.batch_size} = {steps * cfg.batch_size / frames:.2f} "
        f"epochs of {frames} frames ({len(tasks)} tasks)")
    t = time.time()
    with _threads(1):  # milliseconds a step: more threads only add their overhead
        state = train_state_policy(data, vocab, run / "state", steps, cfg.batch_size, cfg.save_every or 1000, log,
                                   init=start)
    wall["state_policy_s"] = round(time.time() - t, 1)

    perc_dir = run / "perception"
    frames_path = run / "frames" / f"frames-{size}px.zarr"
    if not (perc_dir / "done.json").is_file():
        log(f"perceived: the views at {size} px (cache-frames)")
        t = time.time()
        run_cache_frames(FramesConfig(size=size, root=cfg.root, tasks=tasks, out=frames_path, workers=workers,
                                      compression="zstd"))  # read once, whole: the smaller layout
        wall["frames_s"] = round(time.time() - t, 1)
        log(f"perceived: the perception net, {epochs} epochs")
        t = time.time()
        with _threads(threads):
            perception, perc_record = train_perception(data, refs, frames_path, perc_dir, epochs, vocab, log,
                                                       init=start)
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
        net = Perception.make_net(done["config"])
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
