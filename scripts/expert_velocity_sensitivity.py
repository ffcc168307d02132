"""How much does the scripted expert's success depend on knowing the target's velocity? (issue 13, session 11)

The expert is run with the velocity of its current target as it perceives it (the object's qvel, read by its lead
and as the start of its physics prediction) scaled by each factor, on validation seeds 900,000..; one JSON line
per factor with the successes per task. A learned model that cannot read the velocity from its frames faces the
same law with the velocity it guesses.

    PYTHONPATH=. .venv/bin/python scripts/expert_velocity_sensitivity.py base-1,speed-2 10 1.0,0.5,1.5
"""

import json
import sys

import numpy as np

from dynagrasp_data.collect.experts import make_expert
from dynagrasp_data.sim.env import make_env

VAL_SEED = 900_000


def run(task: str, seed: int, vscale: float) -> bool:
    """One expert episode in which the expert sees its target's velocity scaled by ``vscale``."""
    env = make_env(task, render_images=False)
    expert = make_expert(env)
    obs, info = env.reset(seed=seed)
    expert.reset(obs, info)
    while True:
        dof = env.ids.object_dof[expert._obj()]
        true_v = env.data.qvel[dof:dof + 3].copy()
        env.data.qvel[dof:dof + 3] = true_v * vscale  # what the expert perceives (act() only reads the state)
        action = np.asarray(expert.act(obs, info), np.float32)
        env.data.qvel[dof:dof + 3] = true_v  # the simulation goes on with the true velocity
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    env.close()
    return bool(info["success"])


def main() -> None:
    tasks, episodes = sys.argv[1].split(","), int(sys.argv[2])
    for scale in (float(x) for x in sys.argv[3].split(",")):
        row = {t: sum(run(t, VAL_SEED + i, scale) for i in range(episodes)) for t in tasks}
        print(json.dumps({"vscale": scale, "episodes": episodes, **row}), flush=True)


if __name__ == "__main__":
    main()
