"""``dynagrasp_replay``: a LeRobot policy that replays a DynaGrasp-1600 dataset's recorded actions.

The benchmark's oracle check, run with LeRobot's own tools: the env is deterministic, so for the seeds a dataset was
collected with, replaying its actions succeeds, and ``lerobot-eval`` and ``dynagrasp eval`` must agree episode by
episode. Each chunk is looked up from the observation alone (no episode counter, so any batch size, chunking or
tool works): the recorded frames whose 9-D state equals the observed one (exactly, the env is deterministic), and
among those the one whose front view is nearest (the state alone cannot tell episodes apart at their first
frame, where the arm has not moved yet). Make a checkpoint with :func:`lerobot_env_dynagrasp.replay.make_replay_checkpoint`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim.optimizers import AdamWConfig

from dynagrasp_data.features import OBS_IMAGES, OBS_STATE


@PreTrainedConfig.register_subclass("dynagrasp_replay")
@dataclass
class DynagraspReplayConfig(PreTrainedConfig):
    n_obs_steps: int = 1
    chunk_size: int = 10  # H: actions returned per lookup
    n_action_steps: int = 5  # M: executed before the next lookup (select_action); dynagrasp eval's default
    num_frames: int = 0  # recorded frames held in the checkpoint (sizes the buffers)
    thumbnail: int = 16  # px of the front-view thumbnails that tell episodes apart
    state_tolerance: float = 1e-6  # max |state - recorded| counted as the same state
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.IDENTITY,
                                 "ACTION": NormalizationMode.IDENTITY})

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(f"n_action_steps must be in [1, chunk_size={self.chunk_size}], got {self.n_action_steps}")
        if self.num_frames < 0 or self.thumbnail < 1:
            raise ValueError("num_frames must be >= 0 and thumbnail >= 1")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=0.0)  # nothing to train (forward raises)

    def get_scheduler_preset(self):
        return None

    def validate_features(self) -> None:
        for key in (OBS_STATE, OBS_IMAGES["front"]):
            if key not in self.input_features:
                raise ValueError(f"the replay policy looks frames up by {OBS_STATE} and {OBS_IMAGES['front']}; "
                                 f"{key} is not among its input features")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
