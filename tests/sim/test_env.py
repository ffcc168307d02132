import gymnasium as gym
import numpy as np
import pytest

from dynagrasp_data.features import CAMERAS, IMAGE_SIZE, STATE_DIM
from dynagrasp_data.sim import make_env
from dynagrasp_data.sim.tasks import task_names
from tests.helpers import HOLD


@pytest.mark.parametrize("name", task_names())
def test_every_task_builds_resets_steps_and_its_target_moves(name, env_cache):
    env = env_cache(name)
    obs, info = env.reset(seed=7)
    assert env.observation_space.contains(obs)
    for cam in CAMERAS:
        img = obs["pixels"][cam]
        assert img.shape == (IMAGE_SIZE, IMAGE_SIZE, 3) and img.dtype == np.uint8
        assert img.std() > 5, f"{cam} view looks blank"
    assert obs["agent_pos"].shape == (STATE_DIM,) and obs["agent_pos"].dtype == np.float32
    assert info["instruction"] and info["success"] is False
    target = env.spec_task.targets[0]
    start = info["objects"][target]["pos"].copy()
    speed0 = np.linalg.norm(info["objects"][target]["linvel"][:2])
    assert speed0 > 0.03, "target must move from the first frame"
    for _ in range(30):  # one second, robot holding still
        obs, reward, terminated, truncated, info = env.step(HOLD)
        assert np.all(np.isfinite(obs["agent_pos"]))
    assert not terminated and not truncated and reward == 0.0
    assert np.linalg.norm(info["objects"][target]["pos"][:2] - start[:2]) > 0.03


@pytest.mark.parametrize("name", ["base-1", "obstacle-3", "amount-4", "environment-2"])
def test_seeded_reset_is_deterministic_across_instances(name, env_cache):
    a = env_cache(name)
    b = make_env(name)
    try:
        oa, ia = a.reset(seed=11)
        ob, ib = b.reset(seed=11)
        for cam in CAMERAS:
            np.testing.assert_array_equal(oa["pixels"][cam], ob["pixels"][cam])
        for _ in range(10):
            oa, *_ = a.step(np.array([0.01, 0.0, -0.01, 0.0, 0.0, 0.05, 0.0]))
            ob, *_ = b.step(np.array([0.01, 0.0, -0.01, 0.0, 0.0, 0.05, 0.0]))
        np.testing.assert_array_equal(oa["agent_pos"], ob["agent_pos"])
        np.testing.assert_array_equal(oa["pixels"]["front"], ob["pixels"]["front"])
        assert ia["episode"] == ib["episode"]
        _, ic = a.reset(seed=12)
        assert ic["episode"] != ia["episode"]
    finally:
        b.close()


def test_truncates_at_max_steps():
    env = make_env("base-1", render_images=False, max_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        _, _, terminated, truncated, _ = env.step(HOLD)
    assert truncated and not terminated


@pytest.mark.parametrize("bad", [np.zeros(6), np.zeros((1, 7)), np.array([0, 0, 0, 0, 0, 0, np.nan])])
def test_bad_actions_raise_value_error(bad, env_cache):
    env = env_cache("base-1", render_images=False)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must"):
        env.step(bad)


def test_gymnasium_make_by_id():
    env = gym.make("dynagrasp/obstacle-2", render_images=False)
    obs, info = env.reset(seed=0)
    assert info["task"] == "obstacle-2"
    assert env.unwrapped.render().shape == (IMAGE_SIZE, 3 * IMAGE_SIZE, 3)
    env.close()


@pytest.mark.parametrize("name", ["speed-2", "obstacle-2"])
def test_lerobot_facing_api_success_step_limit_bounds_and_language(name):
    """What lerobot-eval reads: ``info["is_success"]`` (== our ``success``), the registered ``max_episode_steps`` (the
    task's limit), ``task_description`` (the instruction) and observations inside the declared bounds, over a whole
    expert episode."""
    from dynagrasp_data.collect.experts import make_expert
    from dynagrasp_data.sim.tasks import get_task

    env = gym.make(f"dynagrasp/{name}")
    assert env.spec.max_episode_steps == get_task(name).max_steps == env.unwrapped.max_steps
    space = env.observation_space
    assert np.isfinite(space["agent_pos"].low).all() and np.isfinite(space["agent_pos"].high).all()
    obs, info = env.reset(seed=5)
    assert space.contains(obs) and info["is_success"] is False
    assert env.unwrapped.task_description == info["instruction"] and env.unwrapped.task == name
    expert = make_expert(env.unwrapped)
    expert.reset()
    while True:
        obs, reward, terminated, truncated, info = env.step(expert.act())
        assert space["agent_pos"].contains(obs["agent_pos"]), obs["agent_pos"]
        assert info["is_success"] == info["success"] == terminated
        if terminated or truncated:
            break
    assert info["is_success"] and reward == 1.0
    env.close()


def test_actions_move_the_end_effector_and_gripper(env_cache):
    env = env_cache("base-2", render_images=False)
    _, info = env.reset(seed=0)
    ee0 = info["ee_pos"].copy()
    for _ in range(20):
        obs, *_, info = env.step(np.array([0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 1.0]))
    for _ in range(10):
        obs, *_, info = env.step(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    moved = info["ee_pos"] - ee0
    assert moved[1] == pytest.approx(0.20, abs=0.01)  # 20 steps x 1 cm, tracked
    assert abs(moved[0]) < 0.01 and abs(moved[2]) < 0.01
    assert obs["agent_pos"][7:].max() < 0.005  # fingers closed
    # Oversized deltas are clipped to the per-step limit, never rejected.
    _, info = env.reset(seed=0)
    for _ in range(4):
        _, *_, info = env.step(np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0]))
    assert env.controller.target_pos[2] == pytest.approx(0.30 - 4 * 0.025, abs=1e-3)


def test_front_camera_pose_is_the_same_in_every_task(env_cache):
    import mujoco

    poses = set()
    for name in task_names():
        m = env_cache(name).model
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "front")
        poses.add((tuple(np.round(m.cam_pos[cam], 9)), tuple(np.round(m.cam_quat[cam], 9)), float(m.cam_fovy[cam])))
    assert len(poses) == 1
