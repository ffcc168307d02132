"""``dynagrasp train``: fit DynaWM to one frozen base policy, from its chunk store and the demonstrations.

Inputs are read directly (no export step): the LeRobot task datasets under ``root`` and the chunk store
``caches/<vla>-<ckpt>.zarr``, whose provenance must match the datasets on disk (fingerprint, episodes, frames) and the
``--vla`` / ``--ckpt`` asked for, or the job refuses to start (:func:`dynagrasp_data.model.data.check_store`).
Samples and the split by episode: :mod:`dynagrasp_data.model.data`.

Recipe, one for every base policy (separate weights per base policy: the run directory is per vla-ckpt-variant):
  * flow matching as in ``dynawm.py`` (tau = 1 is data), loss on the unpadded action steps only;
  * AdamW (betas 0.9 / 0.95; weight decay on weight matrices only, not on biases, norms or 1-D tokens), linear
    warm-up over ``warmup_steps`` then cosine decay to ``min_lr_ratio * lr`` at ``steps`` (:func:`lr_factor`);
  * gradient clipping at ``grad_clip`` (global L2 norm); ``precision``: bf16 autocast where CUDA supports bf16, fp32
    elsewhere, unless set (``bf16`` runs the same autocast on the CPU, the CUDA path's code on any machine);
  * ``batch_size`` is per process: the global batch is ``batch_size x processes``;
  * optional, beyond the paper: ``aux_target`` > 0 adds ``aux_target x`` an auxiliary MSE asking the video tokens for
    the task target's x, y, vx, vy (privileged labels of ``dynagrasp cache-targets``, standardised on the training
    rows) through a linear head on the tokens pooled per view and time slice (:class:`TargetHead`, the probe's
    readout). The head lives in the training state only; checkpoints hold DynaWM as without it. DynaWM's gradient and
    the head's are clipped apart (``grad_clip`` each; with one global norm a weight of 1 had the head's gradient, norm
    2-8, scale every DynaWM update down 3-8x); ``grad_norm`` is DynaWM's; the logged ``loss`` is the flow term,
    ``aux_loss`` the head's MSE.

Normalisation convention (stated once, here): DynaWM's per-dimension normalisers ``(x - mean) / std`` are fitted once,
before step 0, on the TRAINING episodes only: the action normaliser on the cached base chunks (all H steps) together
with the demonstrated chunks (their unpadded steps) at the same rows, the state normaliser on the states at those
rows; at most ``stats_rows`` rows, evenly spaced through the training rows; std floored at ``norm_eps`` (1e-3, see
:class:`TrainConfig`). The statistics are buffers of the model (saved in ``model.safetensors``) and are also written,
readable, to ``normalization.json``.

Validation (every ``val_every`` steps and at the end): on a fixed set of held-out rows (``--val-fraction`` of each
dataset's episodes; with 0, on training rows, marked ``"on": "train"``), the flow loss with seeded noise and the
action error of the regenerated chunk against the demonstration next to the same error of the raw base chunk
(:meth:`TrainJob.validate`). Loading: ``num_workers`` DataLoader workers started with the ``spawn`` context (a worker
forked from a process that has decoded video fails), ``prefetch_factor`` batches each.

Several processes: ``torchrun --nproc-per-node N -m cli.main train ...`` or
``accelerate launch --multi_gpu --num_processes N -m cli.main train ...`` (DDP through accelerate; on a machine
without CUDA the processes use gloo on the CPU). Each rank reads its own slice of every global batch.

Run directory (``runs/<vla>-<ckpt>-<variant>``)::

    run.json           recipe, world size, precision, machine (CPU, torch's kernel ISA, torch), model config, data
                       (store provenance, datasets, split)
    metrics.jsonl      one JSON object per line: {"event": "train", step, loss, lr, grad_norm, samples_per_s, ...}
                       and {"event": "val", step, on, val_loss, err_*, pos_mm_*, rot_mrad_*, grip_acc_*, grip_switch_acc_*}
                       (* = dynawm | base; see TrainJob.validate)
    checkpoints/step-NNNNNNN/
        config.json, model.safetensors    DynaWM.save_pretrained (weights + normaliser buffers; with --ema, the
                                          moving average of the weights)
        normalization.json                the normaliser statistics and the convention
        provenance.json                   the chunk store's provenance, the datasets, the split, the recipe
        training_state.pt                 step, optimizer and LR-scheduler state (for --resume); with --ema, the
                                          trained weights; with --aux-target, the target head
    checkpoints/last -> step-NNNNNNN

Determinism and resume: the model is initialised from ``seed``; the batches of step ``s`` are a function of
``(seed, s, rank)`` (:class:`~dynagrasp_data.model.data.StepBatchSampler`) and so is the flow noise of step ``s``,
so a run stopped after a checkpoint and resumed with ``--resume`` continues the step count, the LR schedule, the
data order and the losses of a run that never stopped. Resuming refuses a changed recipe or changed data.
"""

from __future__ import annotations

from dynagrasp_data.model.train.config import (  # noqa: F401
    _JSON,
    CHECKPOINTS,
    METRICS_FILE,
    NORM_FILE,
    NORMALIZATION,
    PROVENANCE_FILE,
    RECIPE,
    RECIPE_ADDED,
    RUN_FILE,
    RUN_FORMAT,
    SIZE_RECIPES,
    STATE_FILE,
    ClosedLoop,
    TrainConfig,
    default_size,
    resolve_tasks,
)
from dynagrasp_data.model.train.job import (  # noqa: F401
    TrainJob,
    TrainResult,
    _record,
    run_train,
)
from dynagrasp_data.model.train.loader import (  # noqa: F401
    BatchLoader,
    _Batches,
    _collate,
    _tensors,
    _worker_init,
)
from dynagrasp_data.model.train.objective import (  # noqa: F401
    FlowObjective,
    TargetHead,
    lr_factor,
    make_optimizer,
    make_scheduler,
    noise_seed,
    static_history,
)

__all__ = ["TrainConfig", "TrainJob", "TrainResult", "lr_factor", "make_optimizer", "make_scheduler", "run_train"]
