"""``lerobot-train`` whose ``--resume`` ends at the weights of an uninterrupted run:
``python -m dynagrasp_data.cache.resumable_train <lerobot-train flags>`` (what ``finetune-base`` runs).

lerobot 0.6.1 restores the optimiser, the scheduler, the RNG states and the sampler's position on ``--resume``, but
every ``DataLoader`` iterator draws its base seed from the global torch RNG when it is created. An uninterrupted run
draws it at step 0; a resumed one draws it after restoring the RNG state of its checkpoint, so every later random
draw of the policy (diffusion noise and timesteps, ACT's latent sample and dropout, random crops) is shifted by one
and the weights drift apart (measured: ACT, 4 steps resumed at step 2, max |weight difference| 3e-5; with this
entry point 0). Here a ``DataLoader`` built without a generator gets a private one, so the global RNG is the
policy's alone. The base seed only seeds the loader's worker processes, whose datasets draw nothing at random
unless lerobot's image augmentation is switched on (it is off: ``--dataset.image_transforms.enable`` defaults to
false), and the sampler's order is lerobot's own function of (seed, epoch).
"""

from __future__ import annotations

import torch
import torch.utils.data

#: the private generator's seed (any constant: what matters is that it is not the global RNG)
LOADER_SEED = 0


def use_private_loader_generators() -> None:
    """Every ``DataLoader`` (and subclass, e.g. accelerate's shards) built without ``generator=`` gets a private one."""
    cls = torch.utils.data.DataLoader
    if getattr(cls.__init__, "_dynagrasp_private_generator", False):
        return
    init = cls.__init__

    def __init__(self, *args, generator=None, **kwargs):
        if generator is None:
            generator = torch.Generator().manual_seed(LOADER_SEED)
        init(self, *args, generator=generator, **kwargs)

    __init__._dynagrasp_private_generator = True
    cls.__init__ = __init__


def main() -> None:
    use_private_loader_generators()
    from lerobot.scripts.lerobot_train import main as lerobot_train

    lerobot_train()  # reads its flags from sys.argv, as the lerobot-train command does


if __name__ == "__main__":
    main()
