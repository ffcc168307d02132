"""The LeRobot env plugin: discovered by LeRobot itself, the datasets' features, one vector env per task, and the
real ``lerobot-eval`` / ``lerobot-train`` CLIs on DynaGrasp-32, agreeing with ``dynagrasp eval`` episode by episode."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ENV = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}


def _config(**kw):
    from lerobot.envs.factory import make_env_config
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # what lerobot-eval / lerobot-train do first: imports lerobot_env_dynagrasp
    return make_env_config("dynagrasp", **kw)


def test_lerobot_discovers_the_plugin_and_its_features_are_the_datasets():
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from dynagrasp_data.collect.recorder import dataset_features

    cfg = _config(task="speed-2")
    assert cfg.type == "dynagrasp" and cfg.fps == 30 and cfg.tasks == ["speed-2"]
    want = dataset_to_policy_features(dataset_features())
    assert env_to_policy_features(cfg) == want  # a policy trained on DynaGrasp-1600 runs with no remapping
    assert _config(task="speed").tasks == [f"speed-{i}" for i in range(1, 7)] and len(_config(task="all").tasks) == 32
    with pytest.raises(ValueError, match="speed"):
        _config(task="sped-2")
    with pytest.raises(ValueError, match="30 Hz"):
        _config(task="speed-2", fps=10)


def test_one_vector_env_per_task_seeded_as_dynagrasp_eval_seeds_its_episodes():
    from dynagrasp_data.sim import make_env

    envs = _config(task="speed-1,base-2", episode_length=7).create_envs(n_envs=2)
    assert {s: sorted(d) for s, d in envs.items()} == {"speed": [1], "base": [2]}
    vec = envs["speed"][1]
    obs, info = vec.reset(seed=[1_000_000, 1_000_001])
    assert obs["pixels"]["front"].shape == (2, 256, 256, 3) and obs["agent_pos"].shape == (2, 9)
    assert list(vec.call("task_description")) == list(info["instruction"])
    assert vec.call("_max_episode_steps") == (7, 7)
    one = make_env("speed-1")
    direct, dinfo = one.reset(seed=1_000_001)
    np.testing.assert_array_equal(obs["pixels"]["front"][1], direct["pixels"]["front"])
    assert info["seed"][1] == dinfo["seed"] == 1_000_001
    for _ in range(7):
        obs, _, terminated, truncated, info = vec.step(np.zeros((2, 7), np.float32))
    assert truncated.all() and not terminated.any() and "final_info" in info
    assert list(info["final_info"]["is_success"]) == [False, False]
    for d in envs.values():
        for v in d.values():
            v.close()


@pytest.mark.slow
def test_async_vector_envs_render_headless():
    vec = _config(task="base-1").create_envs(n_envs=2, use_async_envs=True)["base"][1]
    try:
        obs, _ = vec.reset(seed=[3, 4])
        assert obs["pixels"]["wrist"].std() > 0 and not np.array_equal(obs["pixels"]["front"][0], obs["pixels"]["front"][1])
    finally:
        vec.close()


def _lerobot_eval(policy, out, task, n, seed, batch=1, extra=()):
    cmd = [sys.executable, "-m", "lerobot.scripts.lerobot_eval", f"--policy.path={policy}", "--env.type=dynagrasp",
           f"--env.task={task}", f"--eval.n_episodes={n}", f"--eval.batch_size={batch}", f"--seed={seed}",
           f"--output_dir={out}", "--policy.device=cpu", "--eval.use_async_envs=false", *extra]
    proc = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((out / "eval_info.json").read_text())


@pytest.mark.slow
def test_lerobot_eval_and_dynagrasp_eval_run_the_same_episodes(tiny_root, tmp_path):
    """The replay policy of base-2's demonstrations (seeds 0 and 1): lerobot-eval, three episodes in one vector env
    from --seed 0, and dynagrasp's closed loop (the base arm of `dynagrasp eval`) on seeds 0, 1, 2 give the same
    per-episode successes: the recorded seeds succeed, the unrecorded one does not."""
    from lerobot_env_dynagrasp.replay import make_replay_checkpoint

    from dynagrasp_data.eval.loop import LoopConfig, run_episode
    from dynagrasp_data.policies.lerobot import LeRobotPolicy
    from dynagrasp_data.sim import make_env

    seeds = [e["seed"] for e in json.loads((tiny_root / "base-2" / "meta" / "dynagrasp.json").read_text())["episodes"]]
    assert seeds == [0, 1]
    ckpt = make_replay_checkpoint(tiny_root / "base-2", tmp_path / "replay")
    info = _lerobot_eval(ckpt, tmp_path / "le", "base-2", n=3, seed=0, batch=3)
    (task,) = info["per_task"]
    assert (task["task_group"], task["task_id"]) == ("base", 2)
    lerobot = task["metrics"]["successes"]
    env, base = make_env("base-2"), LeRobotPolicy(ckpt)
    ours = [run_episode(env, base, s, LoopConfig(n_action_steps=5)).success for s in (0, 1, 2)]
    assert lerobot == ours == [True, True, False]
    assert info["overall"]["n_episodes"] == 3 and info["overall"]["pc_success"] == pytest.approx(200 / 3)


@pytest.mark.slow
def test_lerobot_train_evaluates_on_dynagrasp_and_lerobot_eval_scores_its_checkpoint(tiny_root, tmp_path):
    """finetune-base (lerobot-train) with --eval-every: lerobot-train itself rolls the policy out in our env; then
    lerobot-eval on the checkpoint writes per-episode successes, the env's (this 2-step ACT succeeds nowhere)."""
    from dynagrasp_data.cache.finetune import FinetuneConfig, run_finetune

    cfg = FinetuneConfig(vla="act", ckpt="coarse", root=tiny_root, tasks=["base-2"], out=tmp_path, steps=2,
                         batch_size=2, eval_every=2, eval_episodes=1, eval_max_steps=12,
                         extra_args=["--policy.dim_model=32", "--policy.dim_feedforward=64",
                                     "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1"])
    model = run_finetune(cfg)
    log = (tmp_path / "act" / "coarse" / "train.log").read_text()
    per_task = next((ln for ln in log.splitlines() if "Suite per_task aggregated" in ln), "")
    assert "Eval policy at step 2" in log and "'task_group': 'base', 'task_id': 2" in per_task, log[-3000:]
    assert "'successes': [False]" in per_task  # the env's verdict on one 12-step episode
    info = _lerobot_eval(model, tmp_path / "le", "base-2", n=2, seed=1_000_000, extra=["--env.episode_length=12"])
    successes = info["per_task"][0]["metrics"]["successes"]
    assert successes == [False, False] and info["overall"]["pc_success"] == 0.0


def _tiny_history_diffusion(tiny_root, out, stride: int):
    from dynagrasp_data.testing.checkpoints import init_diffusion_checkpoint

    return init_diffusion_checkpoint(tiny_root / "base-2", out, n_obs_steps=2, obs_stride=stride, resize_shape=(32, 32),
                                     down_dims=(16, 32), diffusion_step_embed_dim=16, spatial_softmax_num_keypoints=8,
                                     num_inference_steps=2, noise_scheduler_type="DDIM")


def test_dynagrasp_diffusion_reads_its_observations_obs_stride_steps_apart(tiny_root, tmp_path):
    """``dynagrasp_diffusion``: lerobot's dataset (with the delta timestamps lerobot-train resolves from the config)
    hands it frames t - stride and t, clamped at the episode's start; in a rollout its queue keeps every step and
    gives the model the same two frames, so the rollout's chunk is the offline chunk of those frames."""
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from dynagrasp_data.features import CAMERAS, OBS_IMAGES, OBS_STATE

    ckpt = _tiny_history_diffusion(tiny_root, tmp_path / "d", stride=4)
    assert json.loads((ckpt / "config.json").read_text())["type"] == "dynagrasp_diffusion"
    policy = get_policy_class("dynagrasp_diffusion").from_pretrained(ckpt).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    assert policy.config.observation_delta_indices == [-4, 0]
    assert policy.config.action_delta_indices == list(range(-1, 15))  # Diffusion's own action window, unchanged

    plain = LeRobotDataset("dynagrasp/base-2", root=tiny_root / "base-2")
    strided = LeRobotDataset("dynagrasp/base-2", root=tiny_root / "base-2",
                             delta_timestamps=resolve_delta_timestamps(policy.config, plain.meta))
    start = int(plain.meta.episodes["dataset_from_index"][1])
    for t, want in ((9, [5, 9]), (2, [0, 2])):  # frames before the episode's first are its first
        item = strided[start + t]
        for k, f in enumerate(want):
            assert torch.equal(item[OBS_STATE][k], plain[start + f][OBS_STATE])
            assert torch.equal(item[OBS_IMAGES["front"]][k], plain[start + f][OBS_IMAGES["front"]])

    def frame(f):
        it = plain[start + f]
        return {**{OBS_IMAGES[c]: it[OBS_IMAGES[c]][None] for c in CAMERAS}, OBS_STATE: it[OBS_STATE][None],
                "task": [it["task"]]}

    policy.reset()
    with torch.inference_mode():
        for f in range(10):  # a chunk at step 0 (10 actions), then the queue is empty again at step 10
            policy.select_action(pre(frame(f)))
        torch.manual_seed(7)
        online = post(policy.select_action(pre(frame(10))))
        policy.reset()
        stacked = {k: torch.cat([frame(6)[k], frame(10)[k]])[None] for k in (*(OBS_IMAGES[c] for c in CAMERAS), OBS_STATE)}
        torch.manual_seed(7)
        offline = post(policy.predict_action_chunk(pre({**stacked, "task": frame(10)["task"]})))
    torch.testing.assert_close(online, offline[:, 0])


def test_dynagrasp_diffusion_conditioned_on_the_instruction(tiny_root, tmp_path):
    """``instruction_vocab``: the instruction's words reach the U-Net through lerobot's processors, offline and in a
    rollout; the map starts at zero, so a conditioned policy computes what the same weights without it compute (an
    ``--init-from`` start is unchanged), and once trained another basket's instruction gives another chunk. A batch
    without the instruction is refused, not read as an empty one."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot_env_dynagrasp.modeling_dynagrasp_diffusion import bag_of_words

    from dynagrasp_data.features import CAMERAS, OBS_IMAGES, OBS_STATE
    from dynagrasp_data.testing.checkpoints import init_diffusion_checkpoint

    vocab = ["basket", "blue", "green", "red"]
    assert bag_of_words(["Put the red ball in the GREEN basket", "lift it"], vocab).tolist() == [[1, 0, 1, 1], [0] * 4]
    kw = dict(resize_shape=(32, 32), down_dims=(16, 32), diffusion_step_embed_dim=16, spatial_softmax_num_keypoints=8,
              num_inference_steps=2, noise_scheduler_type="DDIM", obs_stride=1)
    plain_ckpt = init_diffusion_checkpoint(tiny_root / "speed-1", tmp_path / "plain", **kw)
    cond_ckpt = init_diffusion_checkpoint(tiny_root / "speed-1", tmp_path / "cond", instruction_vocab=vocab, **kw)
    cls = get_policy_class("dynagrasp_diffusion")
    plain = cls.from_pretrained(plain_ckpt).eval()
    policy = cls.from_pretrained(cond_ckpt).eval()
    assert policy.config.instruction_vocab == vocab and not hasattr(plain.diffusion, "instruction")
    # the weights a checkpoint without the map starts it from (lerobot loads non-strictly: the map stays zero)
    missing = policy.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing == ["diffusion.instruction.weight"] and not policy.diffusion.instruction.weight.any()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(cond_ckpt))
    it = LeRobotDataset("dynagrasp/speed-1", root=tiny_root / "speed-1")[5]
    obs = {**{OBS_IMAGES[c]: it[OBS_IMAGES[c]][None] for c in CAMERAS}, OBS_STATE: it[OBS_STATE][None]}
    green, blue = "put the red ball in the green basket", "put the red ball in the blue basket"

    def offline(batch):  # lerobot's offline path stacks the images' observation step, not the state's
        b = pre(batch)
        return {**b, OBS_STATE: b[OBS_STATE].unsqueeze(1)}

    def chunk(p, task):
        torch.manual_seed(3)
        with torch.inference_mode():
            p.reset()
            return post(p.predict_action_chunk(offline({**obs, "task": [task]})))

    torch.testing.assert_close(chunk(policy, green), chunk(plain, green))  # zero map: the start is unchanged
    with torch.no_grad():
        policy.diffusion.instruction.weight.normal_()
    assert not torch.allclose(chunk(policy, green), chunk(policy, blue))
    torch.testing.assert_close(chunk(policy, green), chunk(policy, "PUT the red ball in the green basket!"))
    with torch.inference_mode():  # a rollout: the queue path hands the model the current instruction
        policy.reset()
        torch.manual_seed(3)
        online = post(policy.select_action(pre({**obs, "task": [blue]})))
    torch.testing.assert_close(online, chunk(policy, blue)[:, 0])
    with pytest.raises(KeyError, match="conditioned on the instruction"), torch.inference_mode():
        policy.reset()
        policy.predict_action_chunk(offline(dict(obs)))
    with pytest.raises(ValueError, match="instruction_vocab"):
        type(policy.config)(instruction_vocab=["Green"])
