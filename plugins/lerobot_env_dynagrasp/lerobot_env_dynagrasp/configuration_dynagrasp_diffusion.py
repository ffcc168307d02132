"""``dynagrasp_diffusion``: lerobot's Diffusion Policy whose observation steps lie ``obs_stride`` control steps apart.

lerobot 0.6.1's Diffusion reads ``n_obs_steps`` *consecutive* frames (``observation_delta_indices`` = -n+1 .. 0).
At 30 Hz a DynaGrasp ball moves 1.3-5.3 mm a step, a fifth of a pixel at the 64 px a CPU can train on, so two
consecutive frames show no motion; the one-frame policy then reads the ball's velocity off where the gripper is
(the experts intercept: near the grasp the gripper is always ahead of the ball) and moves away from a ball that is
displaced (docs/results.md). This type is Diffusion with one more field, ``obs_stride``: its
observation steps are the frames ``t - (n_obs_steps - 1) * obs_stride, ..., t - obs_stride, t``. Everything else
(model, loss, the action window ``t - n_obs_steps + 1 .. t - n_obs_steps + horizon``, its processors) is
Diffusion's; with ``obs_stride`` 1 it is lerobot's Diffusion exactly. Frames before an episode's first are its
first frame, in training (lerobot clamps delta indices to the episode) as in rollouts (the queue starts full of the
first observation).

``instruction_vocab`` (empty: none) conditions the policy on the episode's instruction, as a VLA is: lerobot's
Diffusion reads images and state only, so a multi-task checkpoint cannot tell "put the red ball in the green basket"
from "... in the blue basket" and carries the ball to whichever basket its training favoured (docs/results.md).
The instruction's words (lower case, letters only) that are in the vocabulary become a 0/1 vector,
and a linear map of it, initialised to zero, is added to the U-Net's global conditioning: a checkpoint without it
(``--init-from``) starts out computing exactly what it did. Words outside the vocabulary are ignored.

    lerobot-train --policy.type=dynagrasp_diffusion --policy.n_obs_steps=2 --policy.obs_stride=10 ...
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from lerobot.configs import PreTrainedConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig


@PreTrainedConfig.register_subclass("dynagrasp_diffusion")
@dataclass
class DynagraspDiffusionConfig(DiffusionConfig):
    obs_stride: int = 1  # control steps between two observation steps
    #: (V,) the words of the instructions the policy is conditioned on; empty: not conditioned (lerobot's Diffusion)
    instruction_vocab: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.obs_stride < 1:
            raise ValueError(f"obs_stride must be >= 1, got {self.obs_stride}")
        bad = [w for w in self.instruction_vocab if not re.fullmatch(r"[a-z]+", w)]
        if bad or len(set(self.instruction_vocab)) != len(self.instruction_vocab):
            raise ValueError(f"instruction_vocab must be distinct lower-case words (letters only), got "
                             f"{bad or self.instruction_vocab}")

    @property
    def observation_delta_indices(self) -> list[int]:
        """(n_obs_steps,) frame offsets of the observation steps, oldest first: -(n-1)*stride, ..., -stride, 0."""
        return [k * self.obs_stride for k in range(1 - self.n_obs_steps, 1)]


def instruction_words(text: str) -> list[str]:
    """The words of an instruction as the vocabulary holds them: lower case, letters only, in order."""
    return re.findall(r"[a-z]+", text.lower())
