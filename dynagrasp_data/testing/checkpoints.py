"""Untrained lerobot checkpoints for smoke runs, benchmarks and tests that need a real policy but no training."""

from __future__ import annotations

from pathlib import Path

from dynagrasp_data.datasets import repo_id
from dynagrasp_data.features import ACTION


def _save_untrained(kind: str, stats: str | Path | dict, out: str | Path, seed: int, settings: dict,
                    target: bool = False) -> Path:
    """Build lerobot policy ``kind`` ("act", "diffusion" or "dynagrasp_diffusion") with random weights on DynaGrasp's
    features (three 256 px cameras, 9-D state, 7-D action) and save it with its pre/post-processors to ``out``.
    ``target``: the task state (``observation.environment_state``, min-max normalised over the table's reach)
    in place of the cameras."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    from dynagrasp_data.features import CAMERAS, IMAGE_SIZE, OBS_IMAGES, OBS_STATE, STATE_DIM

    register_third_party_plugins()  # the plugin's policy types
    if not isinstance(stats, dict):
        stats = LeRobotDatasetMetadata(repo_id(Path(stats).name), root=Path(stats)).stats
    feats = {OBS_IMAGES[c]: PolicyFeature(FeatureType.VISUAL, (3, IMAGE_SIZE, IMAGE_SIZE)) for c in CAMERAS}
    feats[OBS_STATE] = PolicyFeature(FeatureType.STATE, (STATE_DIM,))
    if target:
        import numpy as np
        from lerobot.configs.types import NormalizationMode

        from dynagrasp_data.features import OBS_TARGET
        from dynagrasp_data.policies.lerobot import TASK_STATE_FIELDS

        feats = {OBS_STATE: feats[OBS_STATE], OBS_TARGET: PolicyFeature(FeatureType.ENV, (len(TASK_STATE_FIELDS),))}
        reach = np.array([1.0, 1.0, 0.5, 0.5, 1.0, 1.0], np.float32)  # m, m, m/s, m/s, m, m
        stats = {**stats, OBS_TARGET: {"min": -reach, "max": reach, "mean": 0 * reach, "std": reach}}
        settings = {"normalization_mapping": {"STATE": NormalizationMode.MIN_MAX, "ENV": NormalizationMode.MIN_MAX,
                                              "ACTION": NormalizationMode.MIN_MAX}, **settings}
    cfg = make_policy_config(kind, input_features=feats, output_features={ACTION: PolicyFeature(FeatureType.ACTION, (7,))},
                             **{"pretrained_backbone_weights": None, "device": "cpu", **settings})
    torch.manual_seed(seed)
    policy = get_policy_class(kind)(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    for obj in (policy, pre, post):
        obj.save_pretrained(out)
    return Path(out)


def init_act_checkpoint(stats: str | Path | dict, out: str | Path, seed: int = 0, **config) -> Path:
    """Save an *untrained* ACT (random weights, ResNet-18 from scratch, lerobot's layout) to ``out``: a real lerobot
    policy for smoke runs, benchmarks and tests with no training. ``stats``: a dataset directory (its normalisation
    stats are used) or a stats dict. ``config`` overrides ACTConfig fields (e.g. ``dim_model=32`` for a tiny one)."""
    return _save_untrained("act", stats, out, seed, {"chunk_size": 10, "n_action_steps": 10, **config})


def init_diffusion_checkpoint(stats: str | Path | dict, out: str | Path, seed: int = 0, **config) -> Path:
    """Save an *untrained* Diffusion Policy to ``out``, shaped as ``finetune-base --vla diffusion`` trains it (one
    observation step, horizon 16, 10 actions per chunk). ``config`` overrides DiffusionConfig fields: the cost knobs
    (``resize_shape``, ``down_dims``, ``noise_scheduler_type``, ``num_inference_steps``) or a tiny size for tests.
    ``obs_stride`` (or ``n_obs_steps`` > 1) makes it a ``dynagrasp_diffusion`` with that history, as
    ``--obs-steps`` / ``--obs-stride`` train it; ``instruction_vocab`` one conditioned on the instruction (``--instruction``)."""
    n_obs = config.pop("n_obs_steps", 1)
    settings = {"n_obs_steps": n_obs, "horizon": 16, "n_action_steps": 10, "drop_n_last_frames": 7 - n_obs,
                "use_group_norm": True}
    kind = "dynagrasp_diffusion" if n_obs > 1 or "obs_stride" in config or "instruction_vocab" in config else "diffusion"
    return _save_untrained(kind, stats, out, seed, {**settings, **config})


def init_target_diffusion_checkpoint(stats: str | Path | dict, out: str | Path, seed: int = 0, **config) -> Path:
    """:func:`init_diffusion_checkpoint`'s policy on the robot state and the target's state, without images: the
    setting of the ``perceived`` base's state policy (:mod:`dynagrasp_data.cache.perceived`)."""
    n_obs = config.pop("n_obs_steps", 1)
    settings = {"n_obs_steps": n_obs, "horizon": 16, "n_action_steps": 10, "drop_n_last_frames": 7 - n_obs}
    return _save_untrained("dynagrasp_diffusion", stats, out, seed, {**settings, **config}, target=True)


def init_perceived_checkpoint(out: str | Path) -> Path:
    """Save an *untrained* ``perceived`` checkpoint at the sizes ``finetune-base --vla perceived`` trains (perception
    net 32 keypoints x 32 channels at 96 px, views only; Diffusion state policy (64, 128, 256), 20 DDIM steps; held
    basket, binary gripper) with hand-made normalisation stats: the cost of the real base, not its skill."""
    import numpy as np
    import torch

    from dynagrasp_data.cache.perceived import INFERENCE_STEPS, PERCEPTION, STATE_POLICY
    from dynagrasp_data.policies.perceived import PERCEPTION_FORMAT, Perception

    def box(n, lo, hi):
        return {"mean": np.full(n, (lo + hi) / 2, np.float32), "std": np.full(n, (hi - lo) / 4, np.float32),
                "min": np.full(n, lo, np.float32), "max": np.full(n, hi, np.float32)}

    stats = {"observation.state": box(9, -1.0, 1.0), "action": box(7, -0.02, 0.02)}
    settings = {k: v for k, v in STATE_POLICY.items() if k not in ("n_obs_steps",)}
    out = Path(out)
    init_target_diffusion_checkpoint(stats, out, n_obs_steps=STATE_POLICY["n_obs_steps"],
                                     num_inference_steps=INFERENCE_STEPS, **settings)
    torch.manual_seed(0)
    config = {"format": PERCEPTION_FORMAT, "size": 96, "keypoints": PERCEPTION["keypoints"],
              "width": PERCEPTION["width"], "goals": PERCEPTION["goals"], "vocab": [],
              "lag": STATE_POLICY["obs_stride"], "mean": [0.5, 0.0, 0.5, 0.2], "std": [0.1] * 4,
              "state_mean": [0.0] * 9, "state_std": [1.0] * 9, "state_input": False, "gripper": "binary",
              "basket": "held"}
    Perception(Perception.make_net(config), config).save(out)
    return out
