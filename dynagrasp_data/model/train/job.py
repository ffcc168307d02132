"""The training run: its directory, checkpoints, resume, open-loop and closed-loop validation, and the loop
(:class:`TrainJob`, :func:`run_train`)."""

from __future__ import annotations

import copy
import datetime as _dt
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dynagrasp_data.devices import machine
from dynagrasp_data.features import ACTION, ACTION_NAMES, DEFAULT_N_ACTION_STEPS, OBS_STATE, STATE_NAMES
from dynagrasp_data.files import write_json
from dynagrasp_data.model.config import VARIANTS
from dynagrasp_data.model.data import (
    ACTION_IS_PAD,
    BASE_CHUNK,
    TARGET_STATE,
    VIDEO,
    StepBatchSampler,
    TrainingSources,
    WindowDataset,
    open_sources,
)
from dynagrasp_data.model.dynawm import DynaWM
from dynagrasp_data.model.train.config import (
    _JSON,
    CHECKPOINTS,
    METRICS_FILE,
    NORM_FILE,
    NORMALIZATION,
    PROVENANCE_FILE,
    RECIPE_ADDED,
    RUN_FILE,
    RUN_FORMAT,
    STATE_FILE,
    ClosedLoop,
    TrainConfig,
    resolve_tasks,
)
from dynagrasp_data.model.train.loader import BatchLoader, _Batches, _collate, _worker_init
from dynagrasp_data.model.train.objective import (
    FlowObjective,
    TargetHead,
    make_optimizer,
    make_scheduler,
    noise_seed,
    static_history,
)
from dynagrasp_data.progress import OnEvent, Reporter
from dynagrasp_data.settings import setting_diff


@dataclass
class TrainResult:
    run_dir: Path
    checkpoint: Path | None
    step: int
    status: str  # "trained" | "stopped" (stop_after) | "up-to-date" (a resumed run that was already complete)
    train: dict[str, Any] | None = None  # the last train record
    val: dict[str, Any] | None = None  # the last validation record
    model: DynaWM | None = None  # what the checkpoints hold (the moving average of the weights with ema)


class TrainJob:
    """Set up (everything that can be refused is checked here) and :meth:`run` one training run."""

    def __init__(self, cfg: TrainConfig, closed_loop: ClosedLoop | None = None):
        from accelerate import Accelerator

        from dynagrasp_data.datasets import dataset_refs

        self.cfg = cfg
        if cfg.closed_loop_every and closed_loop is None:
            raise ValueError("closed_loop_every needs a closed-loop validator: TrainJob(cfg, closed_loop=...), e.g. "
                             "dynagrasp_data.eval.job.closed_loop_validation (the CLI passes it)")
        self.validator = closed_loop
        if cfg.torch_threads is not None:
            torch.set_num_threads(cfg.torch_threads)
        cuda = torch.cuda.is_available()
        self.precision = cfg.precision or ("bf16" if cuda and torch.cuda.is_bf16_supported() else "no")
        from accelerate.state import AcceleratorState

        if AcceleratorState._shared_state and AcceleratorState().mixed_precision != self.precision:
            AcceleratorState._reset_state()  # a job in this process ran at another precision (accelerate keeps one)
        self.acc = Accelerator(cpu=not cuda, mixed_precision=self.precision)
        self.rank, self.world = self.acc.process_index, self.acc.num_processes
        self.run_dir = cfg.out
        tasks = cfg.tasks or resolve_tasks(cfg.root)
        self.sources: TrainingSources = open_sources(dataset_refs(cfg.root, tasks), cfg.cache, cfg.vla, cfg.ckpt,
                                                     cfg.val_fraction, cfg.split_seed, cfg.takeover_skip)
        self.recipe = {**cfg.recipe(), "tasks": tasks}
        self.data_record = self.sources.describe()
        self.frames = cfg.frames_path() if VARIANTS.get(cfg.variant).vision else None
        if self.frames is not None:
            from dynagrasp_data.stores.frames import FrameStore
            from dynagrasp_data.verify import check_frame_store, raise_if

            FrameStore.open(self.frames).check(self.sources.refs, size=cfg.model_config().video.crop_size)
            raise_if(check_frame_store(self.frames))  # files present (and raw chunks whole); cheap
        self.step = 0
        resume_from = self._check_run_dir()
        self.acc.wait_for_everyone()  # every rank has checked the run directory before the main one writes to it

        if resume_from is not None:
            model = DynaWM.from_pretrained(resume_from)
            if model.config.to_dict() != cfg.model_config().to_dict():
                raise ValueError(f"{resume_from}: the checkpoint's model config differs from size {cfg.size!r} / "
                                 f"variant {cfg.variant!r}")
        elif cfg.init_from is not None:
            torch.manual_seed(cfg.seed)
            init = cfg.init_dir()
            model = DynaWM.from_pretrained(init)
            if model.config.to_dict() != cfg.model_config().to_dict():
                raise ValueError(f"--init-from {init}: the checkpoint's model config differs from size {cfg.size!r} / "
                                 f"variant {cfg.variant!r} / frame stride {cfg.frame_stride} / motion {cfg.motion} / norm eps "
                                 f"{cfg.norm_eps}")
            self.stats_counts = {"init_from": str(init)}  # its normalisers are kept, fitted on its own data
        else:
            torch.manual_seed(cfg.seed)
            model = DynaWM(cfg.model_config())
            base, actions, states = WindowDataset.from_sources(self.sources, "train", vision=False).statistics_arrays(
                cfg.stats_rows)
            model.fit_normalizers(torch.from_numpy(base), torch.from_numpy(actions), torch.from_numpy(states))
            self.stats_counts = {"rows": len(base), "base_chunk_steps": int(base.shape[0] * base.shape[1]),
                                 "demonstrated_steps": len(actions), "states": len(states)}
        self.model = model.to(self.acc.device)
        #: the weights checkpoints and validations use: the trained ones' moving average, or None (the trained ones).
        #: A resumed run's checkpoint holds the average; its training state holds the trained weights.
        self.ema = copy.deepcopy(self.model).requires_grad_(False).eval() if cfg.ema else None
        self.vision = model.variant.vision
        #: store dataset id -> the target-state labels (F, 4) by global frame, with ``aux_target``; else None
        self.targets = self._target_labels() if cfg.aux_target else None
        self.head = self._target_head() if self.targets is not None else None
        flow = FlowObjective(self.model, self.head, cfg.aux_target).to(self.acc.device)
        self._flow = flow
        optimizer = make_optimizer(flow, cfg)
        self.scheduler = make_scheduler(optimizer, cfg)
        if resume_from is not None:
            state = torch.load(resume_from / STATE_FILE, map_location="cpu", weights_only=True)
            if self.ema is not None:
                self.model.load_state_dict(state["model"])
            if self.head is not None:
                self.head.load_state_dict(state["target_head"])
            optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.step = int(state["step"])
            self.stats_counts = state.get("stats_counts", {})
        self.objective, self.optimizer = self.acc.prepare(flow, optimizer)
        self._val_data: WindowDataset | None = None
        if self.acc.is_main_process:
            self._start_files(resumed=resume_from is not None)
        self.acc.wait_for_everyone()

    def _target_labels(self) -> dict[int, np.ndarray]:
        """The target-state store's labels of the training datasets' first goal, (F, 4) each (refused unless the
        store matches them)."""
        from dynagrasp_data.stores.targets import TargetStore

        path = self.cfg.targets_path()
        try:
            store = TargetStore.open(path)
        except FileNotFoundError:
            raise FileNotFoundError(
                f"--aux-target needs the target-state store {path}; make it with `dynagrasp cache-targets --root "
                f"{self.cfg.root} --task {','.join(r.name for r in self.sources.refs)} --out {path}`") from None
        store.check(self.sources.refs)
        return {d: store.read(ref.name)[:, 0] for d, ref in zip(self.sources.store_ids, self.sources.refs, strict=True)}

    def _target_head(self) -> TargetHead:
        """A fresh target head (seeded after the model), its label statistics over the training rows."""
        rows = []
        for d, ref in zip(self.sources.store_ids, self.sources.refs, strict=True):
            mine = self.sources.train[self.sources.train[:, 1] == d]  # (n_d, 4) row, d, episode, frame
            starts = np.concatenate([[0], np.cumsum(ref.episode_lengths)])
            rows.append(self.targets[d][starts[mine[:, 2]] + mine[:, 3]])
        labels = torch.from_numpy(np.concatenate(rows).astype(np.float64))  # (n, 4)
        v = self.model.config.video
        torch.manual_seed(self.cfg.seed + 1)
        return TargetHead(v.num_views, v.padded_frames // v.tubelet_size, self.model.config.dit.width,
                          labels.mean(0).float(), labels.std(0).float()).to(self.acc.device)

    @property
    def is_main(self) -> bool:
        return self.acc.is_main_process

    @property
    def served(self) -> DynaWM:
        """The model a checkpoint holds: the moving average if there is one, else the trained weights."""
        return self.ema if self.ema is not None else self.model

    # ------------------------------------------------------------------ run directory
    def _check_run_dir(self) -> Path | None:
        """The checkpoint to resume from (None: a fresh run); refuses what must not be overwritten or continued."""
        run = self.run_dir / RUN_FILE
        last = self.run_dir / CHECKPOINTS / "last"
        has_checkpoint = (last / STATE_FILE).is_file()
        if not self.cfg.resume:
            if run.exists():
                what = "pass --resume to continue it" if has_checkpoint else \
                    "it ended before its first checkpoint: pass --resume to start it again from step 0"
                raise FileExistsError(f"{self.run_dir} holds a run already; {what}, or --out to train elsewhere")
            return None
        if not run.is_file():
            raise FileNotFoundError(f"--resume: no run in {self.run_dir} (no {RUN_FILE}); drop --resume to start one "
                                    "there")
        saved = json.loads(run.read_text())
        had = {**RECIPE_ADDED, **saved["recipe"]}
        diffs = setting_diff(had, self.recipe, self.recipe, have_name="run has")
        if saved.get("world_size") != self.world:
            diffs.append(f"processes: run has {saved.get('world_size')}, now {self.world} (the data order depends on it)")

        def same(d: dict) -> list:  # the datasets by content and the base by checkpoint, wherever they now live
            return [{k: v for k, v in x.items() if k != "root"} for x in d["datasets"]] + [d["split"]]

        def base(d: dict) -> dict:
            return {k: v for k, v in (d["store_provenance"].get("policy") or {}).items() if k != "path"}

        now = json.loads(json.dumps(self.data_record))
        if same(saved["data"]) != same(now):
            diffs.append("data: the datasets (fingerprints, episodes) or the split changed since the run started")
        if base(saved["data"]) != base(now):
            diffs.append("the chunk store's base policy changed since the run started")
        if diffs:
            raise ValueError(f"--resume: {self.run_dir} was started with another recipe or data:\n  " + "\n  ".join(diffs))
        # a run killed before its first checkpoint has nothing to continue: it starts again from step 0 (same recipe,
        # same seed: the run an uninterrupted one would have been)
        return last.resolve() if has_checkpoint else None

    def _start_files(self, resumed: bool) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        metrics = self.run_dir / METRICS_FILE
        if resumed:  # drop records written after the checkpoint we continue from (they will be written again)
            keep = [ln for ln in metrics.read_text().splitlines() if (r := _record(ln)) and r["step"] <= self.step] \
                if metrics.exists() else []  # (a line torn by a kill or a full disk is dropped)
            metrics.write_text("".join(ln + "\n" for ln in keep))
            return
        record = {
            "format": RUN_FORMAT,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "recipe": self.recipe,
            "world_size": self.world,
            "torch_threads": torch.get_num_threads(),
            "global_batch": self.cfg.batch_size * self.world,
            "mixed_precision": self.precision,
            "machine": machine(),  # not compared on --resume: recorded to tell why a rebuild elsewhere differs
            "model": self.model.config.to_dict(),
            "normalization": NORMALIZATION,
            "data": self.data_record,
            "frames": str(self.frames) if self.frames is not None else "decoded from the videos",
        }
        write_json(self.run_dir / RUN_FILE, record, **_JSON)
        metrics.write_text("")

    def _log(self, record: dict[str, Any], on_event: OnEvent | None) -> None:
        with open(self.run_dir / METRICS_FILE, "a") as f:
            f.write(json.dumps(record) + "\n")
        if on_event:
            on_event(record)

    # ------------------------------------------------------------------ checkpoints
    def save(self) -> Path:
        """Write the checkpoint of the current step (main process) and point ``last`` at it."""
        ckpts = self.run_dir / CHECKPOINTS
        final = ckpts / f"step-{self.step:07d}"
        tmp = ckpts / f".{final.name}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        self.served.save_pretrained(tmp)
        norm = {"convention": NORMALIZATION, "fitted_on": self.stats_counts}
        for name, n, names in (("action", self.model.action_norm, ACTION_NAMES), ("state", self.model.state_norm, STATE_NAMES)):
            norm[name] = {"names": list(names), "mean": n.mean.tolist(), "std": n.std.tolist()}
        write_json(tmp / NORM_FILE, norm, **_JSON)
        write_json(tmp / PROVENANCE_FILE, {**self.data_record, "recipe": self.recipe, "step": self.step,
                                           "loop": self.loop_record()}, **_JSON)
        state = {"step": self.step, "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                 "world_size": self.world, "stats_counts": self.stats_counts}
        if self.ema is not None:
            state["model"] = self.model.state_dict()  # the trained weights (the checkpoint holds their average)
        if self.head is not None:
            state["target_head"] = self.head.state_dict()
        torch.save(state, tmp / STATE_FILE)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        self._point("last", final)
        best = (ckpts / "best").resolve() if (ckpts / "best").is_symlink() else None
        for old in sorted(p for p in ckpts.glob("step-*") if p.is_dir())[:-self.cfg.keep_checkpoints]:
            if old.resolve() != best:
                shutil.rmtree(old)
        return final

    def _point(self, name: str, target: Path) -> None:
        ckpts = self.run_dir / CHECKPOINTS
        link = ckpts / f".{name}.tmp"
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(target.name)
        os.replace(link, ckpts / name)

    def loop_record(self) -> dict[str, Any]:
        """The closed loop this DynaWM is for, which ``eval`` checks: latency K (its targets), the frame stride of
        its history, and the executed actions M of the closed-loop validation that chooses among its checkpoints
        (None without one: M is then no property of the checkpoint, whose targets are whole chunks)."""
        return {"latency_steps": self.cfg.latency_steps, "frame_stride": self.model.config.video.frame_stride,
                "n_action_steps": DEFAULT_N_ACTION_STEPS if self.cfg.closed_loop_every else None}

    # ------------------------------------------------------------------ closed-loop validation
    def closed_loop(self, checkpoint: Path) -> dict[str, Any]:
        """Both arms (frozen base, base + this checkpoint) on ``closed_loop_episodes`` validation seeds per task,
        run by the validator handed in (:data:`ClosedLoop`); its results go to ``closed_loop/<checkpoint>/``."""
        cfg = self.cfg
        policy = self.data_record["store_provenance"].get("policy", {})
        records, seconds = self.validator(checkpoint, vla=cfg.vla, ckpt=cfg.ckpt, tasks=self.recipe["tasks"],
                                          episodes=cfg.closed_loop_episodes, policy_path=policy.get("path"),
                                          latency_steps=cfg.closed_loop_latency, workers=cfg.closed_loop_workers,
                                          out=self.run_dir / "closed_loop" / checkpoint.name)
        rate = {arm: [r["success"] for r in records if r["arm"] == arm] for arm in ("base", "dynawm")}
        per_task = {t: sum(r["success"] for r in records if r["arm"] == "dynawm" and r["task"] == t)
                    for t in self.recipe["tasks"]}
        return {"event": "closed_loop", "step": self.step, "split": "val", "latency_steps": cfg.closed_loop_latency,
                "episodes": len(rate["dynawm"]), "success_dynawm": float(np.mean(rate["dynawm"])),
                "success_base": float(np.mean(rate["base"])), "dynawm_successes_per_task": per_task,
                "seconds": seconds}

    def _best_so_far(self) -> float:
        metrics = self.run_dir / METRICS_FILE
        recs = [json.loads(ln) for ln in metrics.read_text().splitlines() if ln] if metrics.exists() else []
        return max((r["success_dynawm"] for r in recs if r["event"] == "closed_loop"), default=-1.0)

    # ------------------------------------------------------------------ validation
    def _val_rows(self) -> tuple[str, np.ndarray]:
        on, table = ("val", self.sources.val) if len(self.sources.val) else ("train", self.sources.train)
        pick = np.unique(np.linspace(0, len(table) - 1, min(len(table), self.cfg.val_samples)).round().astype(np.int64))
        return on, table[pick]

    @torch.no_grad()
    def validate(self) -> dict[str, Any]:
        """Flow loss and per-channel errors on the fixed validation rows, sharded over the ranks and summed.

        For the regenerated chunk (``*_dynawm``: 10 Euler steps; seeded noise for the noise-start variants) and the
        raw base chunk (``*_base``), against the demonstration, over the unpadded steps:
        ``pos_mm_*`` mean L2 of (dx, dy, dz) in mm per step; ``rot_mrad_*`` mean L2 of (drx, dry, drz) in mrad;
        ``grip_acc_*`` the gripper as a decision (command >= 0.5 means closed) agreeing with the demonstration's;
        ``grip_switch_acc_*`` the same over the steps of chunks in which the demonstration opens or closes (where
        the decision and its timing matter). ``err_*`` (7-D L2, gripper beside metres) is kept for comparison with
        older runs; it is dominated by the gripper and is not a model-selection metric. ``motion_mm`` (variants with
        vision): mean L2 in mm per step between the regenerated chunk and the one regenerated from a *static*
        history (every frame the newest, :func:`static_history`): how much the chunk depends on the motion the
        history shows; near 0, the model ignores the target's motion."""
        on, rows = self._val_rows()
        if self._val_data is None:
            self._val_data = WindowDataset(self.sources.store_path, dict(zip(self.sources.store_ids, self.sources.refs,
                                                                             strict=True)), rows, vision=self.vision,
                                           frames=self.frames, stride=self.model.config.video.frame_stride,
                                           latency=self.cfg.latency_steps, targets=self.targets)
        mine = np.arange(len(rows))[self.rank::self.world]
        model, dev = self.served, self.acc.device
        model.eval()
        names = ["loss", "steps", "err_dynawm", "err_base", "pos_dynawm", "pos_base", "rot_dynawm", "rot_base",
                 "grip_dynawm", "grip_base", "switch_steps", "switch_dynawm", "switch_base", "motion"]
        sums = torch.zeros(len(names), dtype=torch.float64, device=dev)
        aux = torch.zeros(3, 4, dtype=torch.float64, device=dev)  # per field: squared error, sum y, sum y^2
        for k, lo in enumerate(range(0, len(mine), self.cfg.batch_size)):
            batch = self._val_data.batch(mine[lo:lo + self.cfg.batch_size].tolist())
            batch = {key: v.to(dev) for key, v in batch.items()}
            g = torch.Generator(device=dev).manual_seed(noise_seed(self.cfg.seed, k, self.rank, stream=1))
            with self.acc.autocast():
                loss, tokens = model.loss(batch[BASE_CHUNK], batch.get(VIDEO), batch[OBS_STATE], batch[ACTION],
                                          action_is_pad=batch[ACTION_IS_PAD], generator=g, return_tokens=True)
                if self.head is not None:
                    if self.ema is not None:  # the head was fitted to the trained weights' tokens, not the average's
                        tokens = self.model.video_encoder(batch[VIDEO])
                    y = self.head.standardise(batch[TARGET_STATE]).double()  # (b, 4)
                    aux += torch.stack([(self.head(tokens).double() - y).pow(2).sum(0), y.sum(0), y.pow(2).sum(0)])
                noise_state = g.get_state()
                pred = model.generate(batch[BASE_CHUNK], batch.get(VIDEO), batch[OBS_STATE], generator=g)
                static = None
                if VIDEO in batch:  # the same noise: only the history's motion differs
                    g.set_state(noise_state)
                    static = model.generate(batch[BASE_CHUNK], static_history(batch[VIDEO]), batch[OBS_STATE], generator=g)
            valid = ~batch[ACTION_IS_PAD]  # (b, H)
            act = batch[ACTION].double()  # (b, H, 7)
            demo_closed = act[..., 6] >= 0.5  # (b, H)
            switch = (demo_closed != demo_closed[:, :1]).any(dim=1, keepdim=True) & valid  # (b, H)
            row = [loss.double() * valid.sum(), valid.sum().double()]
            for part in ("err", "pos", "rot", "grip", "switch"):
                for chunk in (pred.double(), batch[BASE_CHUNK].double()):
                    d = chunk - act  # (b, H, 7)
                    if part == "err":
                        row.append(d.norm(dim=-1)[valid].sum())
                    elif part == "pos":
                        row.append(1e3 * d[..., :3].norm(dim=-1)[valid].sum())
                    elif part == "rot":
                        row.append(1e3 * d[..., 3:6].norm(dim=-1)[valid].sum())
                    else:
                        agree = ((chunk[..., 6] >= 0.5) == demo_closed).double()  # (b, H)
                        row.append(agree[valid if part == "grip" else switch].sum())
                if part == "grip":
                    row.append(switch.sum().double())
            moved = torch.zeros((), dtype=torch.float64, device=dev) if static is None else \
                1e3 * (pred.double() - static.double())[..., :3].norm(dim=-1)[valid].sum()
            row.append(moved)
            sums += torch.stack(row)
        self.model.train()
        sums = self.acc.reduce(sums, "sum") if self.world > 1 else sums
        aux = self.acc.reduce(aux, "sum") if self.world > 1 else aux
        s = dict(zip(names, sums.tolist(), strict=True))
        steps, sw = max(s["steps"], 1.0), max(s["switch_steps"], 1.0)
        out = {"event": "val", "step": self.step, "on": on, "samples": len(rows), "val_loss": s["loss"] / steps}
        for arm in ("dynawm", "base"):
            out |= {f"err_{arm}": s[f"err_{arm}"] / steps, f"pos_mm_{arm}": s[f"pos_{arm}"] / steps,
                    f"rot_mrad_{arm}": s[f"rot_{arm}"] / steps, f"grip_acc_{arm}": s[f"grip_{arm}"] / steps,
                    f"grip_switch_acc_{arm}": s[f"switch_{arm}"] / sw if s["switch_steps"] else None}
        out["switch_steps"] = int(s["switch_steps"])
        out["motion_mm"] = s["motion"] / steps if self.vision else None
        if self.head is not None:  # R^2 of the head on the held-out rows, per field (1: exact, 0: the mean's)
            from dynagrasp_data.stores.targets import FIELDS

            n = max(len(rows), 1)
            sst = (aux[2] - aux[1].pow(2) / n).tolist()  # per field; ~0 for a field that does not vary there
            out["aux_mse"] = aux[0].sum().item() / (4 * n)
            out["aux_r2"] = {f: (1 - e / t if t > 1e-9 * n else None) for f, e, t in zip(FIELDS, aux[0].tolist(), sst,
                                                                                          strict=True)}
        return out

    # ------------------------------------------------------------------ training
    def loader(self, start: int, end: int) -> BatchLoader:
        """This rank's training batches of steps ``start .. end - 1``."""
        cfg = self.cfg
        data = WindowDataset.from_sources(self.sources, "train", vision=self.vision, frames=self.frames,
                                          stride=self.model.config.video.frame_stride, latency=cfg.latency_steps,
                                          targets=self.targets)
        sampler = StepBatchSampler(len(data), cfg.batch_size, cfg.seed, end, start, self.rank, self.world)
        extra: dict[str, Any] = {}
        if cfg.num_workers:
            extra = {"multiprocessing_context": "spawn", "prefetch_factor": cfg.prefetch_factor,
                     "worker_init_fn": _worker_init}
        return BatchLoader(torch.utils.data.DataLoader(_Batches(data), batch_sampler=sampler,
                                                       num_workers=cfg.num_workers, collate_fn=_collate,
                                                       pin_memory=self.acc.device.type == "cuda", **extra))

    def update(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, float]:
        """One optimizer step on ``batch`` (already on the device): (loss, grad norm before clipping, lr used)."""
        g = torch.Generator(device=self.acc.device).manual_seed(noise_seed(self.cfg.seed, self.step, self.rank))
        with self.acc.autocast():
            loss = self.objective(batch, g)
        self.acc.backward(loss)
        grad_norm = self.acc.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        if self.head is not None:  # clipped apart: the fresh head's large gradient must not shrink DynaWM's update
            self.acc.clip_grad_norm_(self.head.parameters(), self.cfg.grad_clip)
        lr = self.scheduler.get_last_lr()[0]
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.ema is not None:
            d = min(self.cfg.ema, (1 + self.step) / (10 + self.step))
            with torch.no_grad():
                torch._foreach_lerp_(list(self.ema.parameters()), list(self.model.parameters()), 1 - d)
        self.step += 1
        return loss.detach(), grad_norm.detach(), lr

    def run(self, on_event: OnEvent | None = None) -> TrainResult:
        """Train from the current step to ``steps`` (or ``stop_after``). ``on_event`` (main process only) gets the
        job's progress (:mod:`dynagrasp_data.progress`; units are optimizer steps, ``total`` = ``steps``; ``start``
        also carries ``end``, ``train_samples``, ``val_samples``) and every metrics record as it is written
        (``train``, ``val``, ``closed_loop``), plus ``{"event": "checkpoint", "step", "path"}``."""
        cfg = self.cfg
        end = min(cfg.steps, cfg.stop_after) if cfg.stop_after else cfg.steps
        on_event = on_event if self.is_main else None
        last_ckpt = (self.run_dir / CHECKPOINTS / "last").resolve() if self.step else None
        if self.step >= end:
            return TrainResult(self.run_dir, last_ckpt, self.step, "up-to-date", model=self.served)
        report = Reporter("train", on_event, cfg.steps, self.step, end=end, train_samples=len(self.sources.train),
                          val_samples=len(self.sources.val))
        with report:
            return self._run(end, last_ckpt, report, on_event)

    def _run(self, end: int, last_ckpt: Path | None, report: Reporter, on_event: OnEvent | None) -> TrainResult:
        cfg, acc = self.cfg, self.acc
        self.model.train()
        train_rec = val_rec = None
        loss_sum, n, t_log = torch.zeros((), device=acc.device), 0, time.perf_counter()
        aux_sum = torch.zeros((), device=acc.device)
        for batch in self.loader(self.step, end):
            batch = {k: v.to(acc.device, non_blocking=True) for k, v in batch.items()}
            loss, grad_norm, lr = self.update(batch)
            if self.head is not None:  # log the flow loss as "loss" (comparable with val_loss and other runs)
                loss, aux_sum = self._flow.last_flow, aux_sum + self._flow.last_aux
            loss_sum += loss
            n += 1
            report.advance(self.step)
            if self.step % cfg.log_every == 0 or self.step == end:
                mean = (acc.reduce(loss_sum, "mean") if self.world > 1 else loss_sum).item() / n
                if not math.isfinite(mean):
                    raise FloatingPointError(f"training loss is {mean} at step {self.step}; last checkpoint "
                                             f"{last_ckpt}")
                dt = time.perf_counter() - t_log
                train_rec = {"event": "train", "step": self.step, "loss": mean, "lr": lr, "grad_norm": grad_norm.item(),
                             "samples_per_s": n * cfg.batch_size * self.world / dt,
                             "epoch": self.step * cfg.batch_size * self.world / len(self.sources.train)}
                if self.head is not None:  # the target head's MSE (standardised units); the step's loss adds W x it
                    train_rec["aux_loss"] = (acc.reduce(aux_sum, "mean") if self.world > 1 else aux_sum).item() / n
                if self.is_main:
                    self._log(train_rec, on_event)
                loss_sum, n, t_log = torch.zeros((), device=acc.device), 0, time.perf_counter()
                aux_sum = torch.zeros((), device=acc.device)
            if self.step % cfg.val_every == 0 or self.step == cfg.steps:
                val_rec = self.validate()
                if self.is_main:
                    self._log(val_rec, on_event)
                t_log = time.perf_counter()
            loop_due = cfg.closed_loop_every and (self.step % cfg.closed_loop_every == 0 or self.step == cfg.steps)
            if self.step % cfg.save_every == 0 or self.step == end or loop_due:
                if self.is_main:
                    last_ckpt = self.save()
                    report.emit("checkpoint", step=self.step, path=str(last_ckpt))
                    if loop_due:
                        best = self._best_so_far()
                        rec = self.closed_loop(last_ckpt)
                        self._log(rec, on_event)
                        if rec["success_dynawm"] > best:
                            self._point("best", last_ckpt)
                acc.wait_for_everyone()
                t_log = time.perf_counter()
        acc.wait_for_everyone()
        status = "trained" if self.step >= cfg.steps else "stopped"
        return TrainResult(self.run_dir, last_ckpt, self.step, status, train_rec, val_rec, self.served)


def run_train(cfg: TrainConfig, on_event: OnEvent | None = None, closed_loop: ClosedLoop | None = None) -> TrainResult:
    """Set up and run ``cfg`` (see :class:`TrainJob`)."""
    return TrainJob(cfg, closed_loop).run(on_event)


def _record(line: str) -> dict | None:
    try:
        return json.loads(line) if line else None
    except json.JSONDecodeError:
        return None
