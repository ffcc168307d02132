"""lerobot-eval on DynaGrasp-32 vs ``dynagrasp eval``: episodes/s of the same policy on the same episodes, side by side.

The policy is the ``dynagrasp_replay`` oracle of a freshly collected dataset (``--episodes`` scripted episodes of
``--task``, collection seeds 0..), so both tools succeed on every episode and run episodes of the same length:

  lerobot     lerobot's own rollout loop (``lerobot.scripts.lerobot_eval.eval_policy``: ``preprocess_observation``,
              the policy's pre/post-processors, ``select_action``) over a SyncVectorEnv of ``--batch`` copies of our
              env made by the plugin (``--env.type=dynagrasp``), renders every step
  dynagrasp   ``dynagrasp eval``'s base arm (``run_episode`` with ``LeRobotPolicy``): one env, one chunk per replan,
              renders only the observations a chunk is planned from

Both execute M = 5 actions per chunk. The two alternate for ``--rounds`` rounds (load from other jobs hits both
alike); the ratio is the median of the per-round ratios. The CLI start-up (imports, policy load: a few seconds for
either tool) is not counted. Per-episode successes are printed too: they must agree (the same episodes).

    .venv/bin/python bench/bench_lerobot_eval.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="base-2")
    ap.add_argument("--episodes", type=int, default=4, help="episodes collected and evaluated per round")
    ap.add_argument("--batch", type=int, default=1, help="lerobot-eval's --eval.batch_size (vector env copies)")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()

    import torch
    from lerobot.envs.factory import make_env_config, make_env_pre_post_processors
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy
    from lerobot.utils.import_utils import register_third_party_plugins
    from lerobot_env_dynagrasp.replay import make_replay_checkpoint

    from dynagrasp_data.collect.runner import CollectConfig, collect
    from dynagrasp_data.eval.loop import LoopConfig, run_episode
    from dynagrasp_data.policies.lerobot import LeRobotPolicy
    from dynagrasp_data.sim import make_env

    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="bench-lerobot-eval-"))
    collect(CollectConfig(tasks=[args.task], episodes=args.episodes, root=tmp / "data"))
    ckpt = make_replay_checkpoint(tmp / "data" / args.task, tmp / "replay", n_action_steps=5)
    seeds = list(range(args.episodes))

    register_third_party_plugins()
    env_cfg = make_env_config("dynagrasp", task=args.task)
    (vec,) = (v for suite in env_cfg.create_envs(n_envs=args.batch).values() for v in suite.values())
    base = LeRobotPolicy(ckpt)
    policy = base.policy.policy
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    env = make_env(args.task)

    rows = []
    for r in range(args.rounds):
        t0 = time.perf_counter()
        info = eval_policy(vec, policy, env_pre, env_post, pre, post, n_episodes=args.episodes, start_seed=0)
        t_le = time.perf_counter() - t0
        le = [bool(e["success"]) for e in info["per_episode"]]
        t0 = time.perf_counter()
        ours = [run_episode(env, base, s, LoopConfig(n_action_steps=5)).success for s in seeds]
        t_dg = time.perf_counter() - t0
        rows.append((args.episodes / t_le, args.episodes / t_dg))
        print(f"round {r}: lerobot-eval {rows[-1][0]:.2f} episodes/s, dynagrasp eval {rows[-1][1]:.2f} episodes/s; "
              f"successes lerobot {le} dynagrasp {ours}{'' if le == ours else '  MISMATCH'}")
    vec.close()
    le_rate = statistics.median(a for a, _ in rows)
    dg_rate = statistics.median(b for _, b in rows)
    ratio = statistics.median(b / a for a, b in rows)
    print(f"\n{args.task}, {args.episodes} episodes x {args.rounds} rounds, lerobot batch {args.batch}, one torch thread")
    print(f"| measure | lerobot-eval | dynagrasp eval | dynagrasp / lerobot |\n| --- | ---: | ---: | ---: |\n"
          f"| episodes/s (median) | {le_rate:.2f} | {dg_rate:.2f} | {ratio:.2f}x |")


if __name__ == "__main__":
    main()
