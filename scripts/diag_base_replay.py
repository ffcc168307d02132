"""Closed loop vs caching, is a learned base fed the same inputs live as from its recorded demonstration? (issue 18)

Replays demonstration ``--episode`` of TASK in the simulator (its seed, the recorded actions) and, every ``--every``
steps, samples the base checkpoint's chunk twice with the same seed: from the live observation (what ``dynagrasp
eval`` feeds it, :func:`lerobot_batch`) and from the recorded dataset frame (what ``cache-chunks`` and lerobot-train
see). Prints the pixel and state differences of the two inputs, the chunk difference (mm a step) and both chunks'
distance to the demonstration's next actions. Equal chunks mean a closed-loop failure is the policy's own, not an
input mismatch.

    PYTHONPATH=. .venv/bin/python scripts/diag_base_replay.py CHECKPOINT ROOT TASK [--episode 0] [--every 15]
"""

import argparse

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dynagrasp_data.datasets import dataset_refs, episode_seeds, repo_id
from dynagrasp_data.features import ACTION, CAMERAS, OBS_IMAGES, OBS_STATE
from dynagrasp_data.policies.lerobot import LeRobotPolicy, lerobot_batch
from dynagrasp_data.sim.env import make_env


def mm(a: np.ndarray, b: np.ndarray) -> float:
    """Mean position distance of two (H, 7) chunks, mm a step."""
    return float(1e3 * np.linalg.norm(a[:, :3] - b[:, :3], axis=1).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="lerobot checkpoint dir (a pretrained_model)")
    ap.add_argument("root", help="collection root")
    ap.add_argument("task")
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--every", type=int, default=15)
    args = ap.parse_args()
    torch.set_num_threads(1)
    TASK, root = args.task, args.root
    ref = dataset_refs(root, [TASK])[0]

    ds = LeRobotDataset(repo_id(TASK), root=f"{root}/{TASK}")
    pol = LeRobotPolicy(args.checkpoint)
    ep = args.episode
    L = ref.episode_lengths[ep]
    first = int(sum(ref.episode_lengths[:ep]))  # the episode's first frame in the dataset
    env = make_env(TASK)
    obs, info = env.reset(seed=episode_seeds(f"{root}/{TASK}")[ep])
    for t in range(L):
        item = ds[first + t]
        if t % args.every == 0:
            live = pol.chunk_batch(lerobot_batch(obs, info["instruction"]), seed=0)[0]
            rec_batch = {OBS_IMAGES[c]: item[OBS_IMAGES[c]][None] for c in CAMERAS}
            rec_batch[OBS_STATE] = item[OBS_STATE][None]
            rec_batch["task"] = [item["task"]]
            rec = pol.chunk_batch(rec_batch, seed=0)[0]
            demo = np.stack([ds[first + min(t + k, L - 1)][ACTION].numpy() for k in range(10)])
            cam = OBS_IMAGES[CAMERAS[0]]
            px = np.abs(lerobot_batch(obs, "")[cam][0].numpy() - item[cam].numpy()).mean() * 255
            st = np.abs(obs["agent_pos"] - item[OBS_STATE].numpy()).max()
            print(f"t={t} pixel err {px:.2f}/255 state err {st:.2e} | live vs recorded chunk {mm(live, rec):.2f} mm; "
                  f"live vs demo {mm(live, demo):.2f}; recorded vs demo {mm(rec, demo):.2f}; "
                  f"demo step {mm(demo, 0 * demo):.2f} mm; gripper live {live[:3, 6].round(2)} recorded {rec[:3, 6].round(2)}")
        obs, _, _, _, info = env.step(item[ACTION].numpy())


if __name__ == "__main__":
    main()
