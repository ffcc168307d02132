"""The closed loop: the expert wrapped as a base policy, latency holds, the frame history, DynaWM regeneration."""

import numpy as np
import pytest
import torch

from dynagrasp_data.collect.experts import make_expert
from dynagrasp_data.eval.loop import (
    DynaWMRef,
    FrameHistory,
    LoopConfig,
    Regenerator,
    decide_gripper,
    execute_gripper,
    hold,
    run_episode,
)
from dynagrasp_data.model.config import DEFAULT_VARIANT
from dynagrasp_data.policies.expert import ExpertPolicy
from dynagrasp_data.policies.lerobot import lerobot_batch
from dynagrasp_data.policies.reactive import ReactivePolicy
from dynagrasp_data.policies.uniform import RandomPolicy
from tests.helpers import (
    save_tiny_act,
    save_tiny_dynawm,
    save_tiny_history_diffusion,
    save_tiny_perceived,
    save_tiny_target_diffusion,
)

SEED = 1_000_000


def expert_actions(env, seed):
    env.reset(seed=seed)
    expert = make_expert(env)
    expert.reset()
    out = []
    while True:
        a = np.asarray(expert.act(), np.float32)
        out.append(a)
        _, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            return np.stack(out), info["success"]


@pytest.mark.parametrize("m", [3, 10])
def test_expert_chunks_reproduce_the_expert_step_for_step(env_cache, m):
    env = env_cache("obstacle-2", render_images=False)
    direct, ok = expert_actions(env, SEED)
    r = run_episode(env, ExpertPolicy(), SEED, LoopConfig(n_action_steps=m))
    assert ok and r.success
    np.testing.assert_array_equal(r.actions, direct)  # bit for bit: the look-ahead is undone exactly
    assert r.chunks == -(-len(direct) // m)


def test_expert_lookahead_leaves_the_env_untouched(env_cache):
    env = env_cache("amount-1", render_images=False)
    env.reset(seed=SEED)
    for _ in range(30):
        env.step(np.zeros(7))
    base = ExpertPolicy()
    base.reset(env, SEED)
    before = (env.data.qpos.copy(), env.data.qvel.copy(), env.data.xpos.copy(), env.controller.target_pos.copy(), env.steps)
    chunk = base.chunk(env, None, None)
    after = (env.data.qpos, env.data.qvel, env.data.xpos, env.controller.target_pos, env.steps)
    assert chunk.shape == (1, 10, 7) and np.abs(chunk[0, :, :3]).max() > 0
    for a, b in zip(before[:4], after[:4], strict=True):
        np.testing.assert_array_equal(a, b)
    assert before[4] == after[4]


def test_random_base_fails_and_is_seeded(env_cache):
    env = env_cache("base-1", render_images=False)
    r1 = run_episode(env, RandomPolicy(), SEED, LoopConfig())
    r2 = run_episode(env, RandomPolicy(), SEED, LoopConfig())
    assert not r1.success and r1.steps == env.max_steps
    np.testing.assert_array_equal(r1.actions, r2.actions)


def test_latency_holds_then_executes_the_stale_chunk(env_cache):
    env = env_cache("speed-2", render_images=False, max_steps=40)
    k, m = 3, 5
    obs, info = env.reset(seed=SEED)
    base = ReactivePolicy(0.0)
    base.reset(env, SEED)
    first = base.chunk(env, obs, info)[0]  # what the policy plans from the first observation
    late = run_episode(env, ReactivePolicy(0.0), SEED, LoopConfig(n_action_steps=m, latency_steps=k))
    now = run_episode(env, ReactivePolicy(0.0), SEED, LoopConfig(n_action_steps=m, latency_steps=0))
    np.testing.assert_array_equal(late.actions[:k], np.stack([hold(0.0)] * k))
    np.testing.assert_array_equal(late.actions[k : k + m], first[:m])
    # the next cycle holds again, with the last gripper command of the chunk before
    np.testing.assert_array_equal(late.actions[k + m : 2 * k + m], np.stack([hold(first[m - 1, 6])] * k))
    np.testing.assert_array_equal(now.actions[:m], first[:m])
    assert late.chunks == -(-40 // (k + m)) and now.chunks == 40 // m
    assert not np.array_equal(late.actions[2 * k + m : 2 * k + 2 * m], now.actions[m : 2 * m])


def test_frame_history_pads_with_the_first_frame():
    def obs(v):
        return {"pixels": {c: np.full((4, 4, 3), v, np.uint8) for c in ("front", "side", "wrist")}}

    h = FrameHistory(5)
    h.reset(obs(1))
    h.push(obs(2))
    h.push(obs(3))
    v = h.video()
    assert v.shape == (1, 3, 5, 3, 4, 4) and v.dtype == np.uint8
    assert v[0, :, :, 0, 0, 0].tolist() == [[1, 1, 1, 2, 3]] * 3  # oldest .. newest, in every view
    for x in (4, 5, 6):
        h.push(obs(x))
    assert h.video()[0, 1, :, 2, 3, 3].tolist() == [2, 3, 4, 5, 6]


def test_dynawm_regenerates_the_executed_chunk(env_cache, tmp_path):
    """The first executed actions are DynaWM's output for the base chunk, the padded first-frame clip and the state
    (a DynaWM with random output layers, whose chunks depend on those inputs)."""
    from dynagrasp_data.model import DynaWM

    tiny_dynawm = save_tiny_dynawm(tmp_path / "random-head", random_head=True)
    env = env_cache("base-2", render_images=True, max_steps=12)
    ref = DynaWMRef.resolve(tiny_dynawm, gripper="raw")
    r = run_episode(env, ReactivePolicy(0.0), SEED, LoopConfig(n_action_steps=5), Regenerator(ref))
    obs, info = env.reset(seed=SEED)
    base = ReactivePolicy(0.0)
    base.reset(env, SEED)
    chunk = base.chunk(env, obs, info)
    video = np.stack([np.stack([obs["pixels"][c]] * 5) for c in ("front", "side", "wrist")]).transpose(0, 1, 4, 2, 3)
    model = DynaWM.from_pretrained(tiny_dynawm).eval()
    want = model.generate(torch.from_numpy(chunk), torch.from_numpy(video)[None], torch.from_numpy(obs["agent_pos"])[None],
                          generator=torch.Generator().manual_seed(SEED))[0, :5].numpy()
    np.testing.assert_allclose(r.actions[:5], want, atol=1e-6)
    assert not np.allclose(r.actions[:5], chunk[0, :5])  # it is not the base chunk
    assert r.dynawm_ms is not None and r.dynawm_ms > 0 and r.chunks == 3


def test_wait_history_runs_the_base_chunks_until_the_history_is_real(env_cache, tmp_path):
    """With ``wait_history`` DynaWM is first called once its window holds no padding (here L = 5 at stride 1: the
    observation at step 4), and the actions before that are the base's chunks; without it, it runs from step 0."""
    tiny = save_tiny_dynawm(tmp_path / "random-head", random_head=True)
    env = env_cache("base-2", render_images=True, max_steps=10)
    base_run = run_episode(env, ReactivePolicy(0.0), SEED, LoopConfig(n_action_steps=2))

    def spied(wait):
        regen = Regenerator(DynaWMRef.resolve(tiny, gripper="raw", wait_history=wait))
        calls, real = [], regen.regenerate_many

        def regenerate_many(states, chunks, videos, robot):
            calls.append((env.steps, videos))
            return real(states, chunks, videos, robot)

        regen.regenerate_many = regenerate_many
        return run_episode(env, ReactivePolicy(0.0), SEED, LoopConfig(n_action_steps=2), regen), calls

    waited, calls = spied(True)
    assert [t for t, _ in calls] == [4, 6, 8]
    first = calls[0][1][0, 0, :, 0]  # (L, H, W) of the front view, red channel
    assert all(not np.array_equal(first[i], first[i + 1]) for i in range(4))  # five distinct frames: no padding
    np.testing.assert_array_equal(waited.actions[:4], base_run.actions[:4])
    assert not np.allclose(waited.actions[4:6], base_run.actions[4:6])  # then DynaWM's chunk
    assert waited.chunks == 5 and waited.dynawm_ms > 0
    always, calls = spied(False)
    assert [t for t, _ in calls] == [0, 2, 4, 6, 8] and not np.allclose(always.actions[:2], base_run.actions[:2])
    with pytest.raises(ValueError, match="--wait-history"):
        DynaWMRef.resolve(save_tiny_dynawm(tmp_path / "nv", variant="no-vision"), wait_history=True)


def test_frame_history_with_a_stride_keeps_every_stride_th_frame():
    def obs(v):
        return {"pixels": {c: np.full((2, 2, 3), v, np.uint8) for c in ("front", "side", "wrist")}}

    h = FrameHistory(5, stride=3)
    h.reset(obs(0))
    assert h.window == 13
    for x in range(1, 14):
        h.push(obs(x))
    assert h.video()[0, 0, :, 0, 0, 0].tolist() == [1, 4, 7, 10, 13]  # t-12, t-9, t-6, t-3, t


def test_gripper_decision_has_hysteresis():
    g = np.array([0.1, 0.5, 0.59, 0.6, 0.5, 0.41, 0.4, 0.55, 1.0], np.float32)
    assert decide_gripper(g, closed=False).tolist() == [0, 0, 0, 1, 1, 1, 0, 0, 1]
    assert decide_gripper(np.array([0.5, 0.45], np.float32), closed=True).tolist() == [1, 1]


def test_a_release_the_chunk_plans_is_executed_from_its_first_action():
    """``release``: a chunk that starts closed and opens later opens from its first action; a chunk that starts open
    (a grasp's closing), that never opens, or that only enters the hysteresis band is the plain decision."""
    late_open = np.array([1, 0.98, 0.97, 0.9, 0.3, 0.02, 0.05, 0.6, 0.9, 1], np.float32)
    assert decide_gripper(late_open, closed=True).tolist() == [1, 1, 1, 1, 0, 0, 0, 1, 1, 1]
    assert decide_gripper(late_open, closed=True, release=True).tolist() == [0] * 10
    closing = np.array([0, 0.1, 0.7, 1, 0.2], np.float32)
    assert decide_gripper(closing, closed=False, release=True).tolist() == decide_gripper(closing, closed=False).tolist()
    band = np.array([1, 0.9, 0.5, 0.45, 0.55], np.float32)
    assert decide_gripper(band, closed=True, release=True).tolist() == [1] * 5
    chunk = np.zeros((1, 10, 7), np.float32)
    chunk[0, :, 6] = late_open
    assert execute_gripper(chunk, "raw", 1.0) is chunk
    released = execute_gripper(chunk, "release", 1.0)
    assert released[0, :, 6].tolist() == [0] * 10 and chunk[0, 0, 6] == 1  # the caller's chunk is left as it was
    np.testing.assert_array_equal(released[0, :, :6], chunk[0, :, :6])
    with pytest.raises(ValueError, match="base_gripper must be one of"):
        LoopConfig(base_gripper="early")


@pytest.mark.parametrize("task, variant", [("base-2", DEFAULT_VARIANT), ("speed-1", "residual")])
def test_untrained_base_start_dynawm_reproduces_its_base_episode_by_episode(env_cache, tmp_path, task, variant):
    """Do-no-harm by construction: at initialisation the default variant (and residual) returns the base chunk
    exactly, so the closed-loop DynaWM arm is the base arm, action for action (reactive coarse base, noise seeded
    per episode)."""
    ref = DynaWMRef.resolve(save_tiny_dynawm(tmp_path / variant, variant=variant))
    assert ref.variant == variant and ref.gripper == "hysteresis"
    env = env_cache(task, render_images=True, max_steps=60)
    for seed in (SEED, SEED + 1):
        base = run_episode(env, ReactivePolicy(0.01), seed, LoopConfig())
        dyn = run_episode(env, ReactivePolicy(0.01), seed, LoopConfig(), Regenerator(ref))
        np.testing.assert_array_equal(dyn.actions, base.actions)
        assert (dyn.success, dyn.steps) == (base.success, base.steps) and dyn.dynawm_ms > 0


def _held_perceived(path):
    import json

    from dynagrasp_data.policies.perceived import PERCEPTION_CONFIG

    save_tiny_perceived(path, 5)
    cfg = json.loads((path / PERCEPTION_CONFIG).read_text())
    (path / PERCEPTION_CONFIG).write_text(json.dumps({**cfg, "basket": "held"}))
    return path


#: a tiny checkpoint of every kind of cacheable base policy's loop path: one frame (act, as the VLAs smolvla, xvla,
#: pi0 and pi0.5 read theirs through the same LeRobotPolicy), an observation history (diffusion), the perceived base
#: per frame and with its held basket, and the reactive base (no weights, no pixels)
DO_NO_HARM_BASES = {
    "reactive": None,
    "act": save_tiny_act,
    "diffusion": lambda p: save_tiny_history_diffusion(p, 5),
    "perceived": lambda p: save_tiny_perceived(p, 5),
    "perceived-held": _held_perceived,
}


def test_every_cacheable_policy_has_a_do_no_harm_case():
    from dynagrasp_data.policies import POLICIES

    one_frame_vlas = {"smolvla", "xvla", "pi0", "pi05"}  # LeRobotPolicy on the current observation, as act
    covered = {n.split("-")[0] for n in DO_NO_HARM_BASES} | one_frame_vlas
    assert {n for n in POLICIES.names() if POLICIES.get(n).cacheable} <= covered


@pytest.mark.parametrize("name", list(DO_NO_HARM_BASES))
def test_an_untrained_dynawm_reproduces_every_base_episode_by_episode(env_cache, tmp_path, name):
    """The same frozen base in both arms: the DynaWM arm renders every step (its frame history) while the base arm
    renders only what its chunks read, and the base's inputs at every replan must not depend on that. With the
    untrained default DynaWM (which returns the base chunk) and the same gripper execution in both arms (DynaWM's
    decision), the two arms execute the same actions, step for step, for every kind of base, at K = 0 and at K = 3
    (where the base arm's rendered steps are another set)."""
    from dynagrasp_data.policies import resolve_policy

    make = DO_NO_HARM_BASES[name]
    vla = name.split("-")[0]
    ref = resolve_policy(vla, "coarse", policy_path=make(tmp_path / name) if make else None)
    regen = Regenerator(DynaWMRef.resolve(save_tiny_dynawm(tmp_path / "dynawm", variant=DEFAULT_VARIANT)))
    env = env_cache("speed-1", render_images=True, max_steps=36)
    for cfg in (LoopConfig(base_gripper="hysteresis"), LoopConfig(latency_steps=3, base_gripper="hysteresis")):
        base_policy = ref.build()
        base = run_episode(env, base_policy, SEED, cfg)
        dyn = run_episode(env, base_policy, SEED, cfg, regen)
        assert dyn.dynawm_chunks == dyn.chunks > 1
        np.testing.assert_array_equal(dyn.actions, base.actions)


@pytest.mark.parametrize("sampling", ["episode", "fresh", "zero"])
def test_noise_start_sampling_modes(tiny_dynawm, sampling):
    """``episode`` and ``zero`` give every replan the same starting noise (the same inputs give the same chunk);
    ``fresh`` draws anew at every replan."""
    regen = Regenerator(DynaWMRef.resolve(tiny_dynawm, sampling=sampling))
    regen.reset(SEED)
    base = np.zeros((1, 10, 7), np.float32)
    video = np.zeros((1, 3, 5, 3, 16, 16), np.uint8)
    a, b = (regen.regenerate(base, video, np.zeros(9, np.float32)) for _ in range(2))
    assert np.array_equal(a, b) == (sampling != "fresh")
    regen.reset(SEED)
    assert np.array_equal(regen.regenerate(base, video, np.zeros(9, np.float32)), a)  # a function of the seed


@pytest.mark.slow
def test_lerobot_base_executes_the_policy_chunk_of_the_current_observation(env_cache, tmp_path):
    from dynagrasp_data.policies import resolve_policy
    from dynagrasp_data.policies.lerobot import LeRobotPolicy

    ckpt = save_tiny_act(tmp_path / "act")
    ref = resolve_policy("act", "coarse", policy_path=ckpt)
    base = ref.build()
    assert base.hash == ref.hash and len(ref.hash) == 64 and base.needs_images
    env = env_cache("base-1", render_images=True, max_steps=12)
    r = run_episode(env, base, SEED, LoopConfig(n_action_steps=5))
    obs, info = env.reset(seed=SEED)
    direct = LeRobotPolicy(ckpt).chunk_batch(lerobot_batch(obs, info["instruction"]))
    np.testing.assert_allclose(r.actions[:5], direct[0, :5], atol=1e-6)
    assert r.chunks == 3 and r.base_ms > 0
    np.testing.assert_array_equal(run_episode(env, base, SEED, LoopConfig(n_action_steps=5)).actions, r.actions)


class _Seeing:
    """Wraps a base and keeps the pixels of every observation it plans from."""

    def __init__(self, base):
        self.base, self.needs_images, self.seen = base, base.needs_images, []

    def reset(self, env, seed):
        self.seen = []
        self.base.reset(env, seed)

    def chunk(self, env, obs, info):
        self.seen.append({c: v.copy() for c, v in obs["pixels"].items()})
        return self.base.chunk(env, obs, info)

    def advance(self, n):
        self.base.advance(n)


@pytest.mark.parametrize("latency", [0, 2])
def test_base_arm_renders_only_where_it_plans_and_runs_the_same_episode(env_cache, tmp_path, latency, monkeypatch):
    from dynagrasp_data.policies import resolve_policy

    base = _Seeing(resolve_policy("act", "coarse", policy_path=save_tiny_act(tmp_path / "act")).build())
    env = env_cache("speed-2", render_images=True, max_steps=23)
    cfg = LoopConfig(n_action_steps=4, latency_steps=latency)
    dense = run_episode(env, base, SEED, cfg, on_frame=lambda obs, info: None)  # a video reads every frame
    dense_seen = base.seen
    renders = []
    render_camera = type(env).render_camera
    monkeypatch.setattr(type(env), "render_camera", lambda self, cam: renders.append(cam) or render_camera(self, cam))
    sparse = run_episode(env, base, SEED, cfg)
    np.testing.assert_array_equal(sparse.actions, dense.actions)
    assert (sparse.steps, sparse.success, sparse.chunks) == (dense.steps, dense.success, dense.chunks)
    assert len(base.seen) == len(dense_seen) == sparse.chunks
    for mine, theirs in zip(base.seen, dense_seen, strict=True):  # the base saw real, identical views
        for c in mine:
            assert mine[c].any()
            np.testing.assert_array_equal(mine[c], theirs[c])
    assert len(renders) == 3 * sparse.chunks  # the reset's observation, then one per replanning point
    assert env.render_images

    def fail_on_the_second_chunk(env, obs, info):
        if base.seen:
            raise FloatingPointError("a base policy that fails mid-episode")
        return type(base).chunk(base, env, obs, info)

    base.chunk = fail_on_the_second_chunk
    with pytest.raises(FloatingPointError):
        run_episode(env, base, SEED, cfg)
    assert env.render_images  # left as it was found


def test_a_base_with_a_history_is_shown_the_frames_it_reads_and_only_those_are_rendered(env_cache, tmp_path,
                                                                                           monkeypatch):
    """A base reading the frame 3 steps back (``dynagrasp_diffusion``): with sparse rendering the loop renders the
    planning observations and the ones 3 steps before them, and the episode is the one where every frame is
    rendered (a video), action for action."""
    from dynagrasp_data.policies import resolve_policy

    base = resolve_policy("diffusion", "coarse", policy_path=save_tiny_history_diffusion(tmp_path / "d", 3)).build()
    assert base.frame_offsets == (-3, 0)
    env = env_cache("speed-2", render_images=True, max_steps=23)
    cfg = LoopConfig(n_action_steps=4)
    dense = run_episode(env, base, SEED, cfg, on_frame=lambda obs, info: None)
    renders = []
    render_camera = type(env).render_camera
    monkeypatch.setattr(type(env), "render_camera", lambda self, cam: renders.append(cam) or render_camera(self, cam))
    sparse = run_episode(env, base, SEED, cfg)
    np.testing.assert_array_equal(sparse.actions, dense.actions)
    assert sparse.chunks == dense.chunks == 6  # planned at steps 0, 4, ..., 20
    # the reset's frame, steps 4, 8, ..., 20 (planning) and 1, 5, ..., 21 (3 before the next plan)
    assert len(renders) == 3 * (1 + 5 + 6)


def test_a_base_on_the_target_state_reads_it_at_the_frames_of_its_history_and_renders_nothing(env_cache, tmp_path,
                                                                                              monkeypatch):
    """A lerobot checkpoint trained on the task state (``observation.environment_state``, no images; the state
    policy of the ``perceived`` base): every chunk is fed the target's x, y, vx, vy at the steps its history reads
    (3 back and now) and its basket's x, y, taken from the simulator, and no view is rendered. It cannot be cached
    from recordings."""
    from dynagrasp_data.features import OBS_TARGET
    from dynagrasp_data.policies import resolve_policy
    from dynagrasp_data.stores.targets import target_fields

    base = resolve_policy("diffusion", "coarse", policy_path=save_tiny_target_diffusion(tmp_path / "d", 3)).build()
    assert base.frame_offsets == (-3, 0) and not base.needs_images and base.reads_target
    env = env_cache("speed-2", render_images=False, max_steps=23)
    fed, seen = [], []
    goal = env.spec_task.success.goals[0].basket

    def follow(obs, info):
        target = target_fields(info["objects"][env.spec_task.targets[0]])
        seen.append(np.concatenate([target, info["baskets"][goal]["pos"][:2]]).astype(np.float32))

    chunk_batch = base.chunk_batch
    monkeypatch.setattr(base, "chunk_batch",
                        lambda b, seed=None, **kw: fed.append(b[OBS_TARGET][0].numpy()) or chunk_batch(b, **kw))
    monkeypatch.setattr(type(env), "render_camera", lambda self, cam: pytest.fail("rendered a view"))
    out = run_episode(env, base, SEED, LoopConfig(n_action_steps=4), on_frame=follow)
    assert out.chunks == len(fed) == 6 and out.steps == 23
    for k, batch in enumerate(fed):  # planned at steps 0, 4, ..., 20
        t = 4 * k
        np.testing.assert_array_equal(batch, np.stack([seen[max(0, t - 3)], seen[t]]))
    assert np.abs(np.diff(np.stack(seen)[:, :2], axis=0)).max() > 0  # the ball moves: the frames differ
    assert np.abs(np.stack(seen)[:, 4:]).min() > 0  # a placing task: its basket's centre, not the lift tasks' 0, 0
    with pytest.raises(ValueError, match="environment_state"):
        next(base.cache_shards([], None, [0], batch_size=1, num_workers=0, on_rows=lambda n: None))


def test_a_perceived_base_sees_only_the_views_of_its_history_and_perceives_each_once(env_cache, tmp_path,
                                                                                  monkeypatch):
    """The ``perceived`` base (perception net + state policy, lag 3): the loop renders and shows it the steps t - 6,
    t - 3 and t of every chunk; each shown step is perceived once, from its views, and the simulator's task state is
    never read."""
    from dynagrasp_data.policies import resolve_policy
    from dynagrasp_data.policies.perceived import Perception

    base = resolve_policy("perceived", "fine", policy_path=save_tiny_perceived(tmp_path / "p", 3)).build()
    env = env_cache("speed-2", max_steps=23)
    perceived = []
    call = Perception.__call__
    monkeypatch.setattr(Perception, "__call__", lambda self, v, s, t: perceived.append(int(env.steps)) or call(self, v, s, t))
    monkeypatch.setattr("dynagrasp_data.policies.lerobot.with_target", lambda *a: pytest.fail("read the task state"))
    out = run_episode(env, base, SEED, LoopConfig(n_action_steps=4))
    assert out.chunks == 6 and out.steps == 23
    reads = {max(0, t + o) for t in range(0, 23, 4) for o in (-6, -3, 0)}  # what the 6 chunks read
    assert set(perceived) >= reads and len(set(perceived)) == len(perceived)  # each once
    # rendered: the steps 0, 3 or 6 before a multiple of 4 (planned_frames), 17 of the 23, not all
    assert perceived == [t for t in range(23) if t % 4 in (0, 1, 2)]
    assert base.needs_images


def test_lerobot_batch_layout():
    obs = {"pixels": {c: np.full((256, 256, 3), 255, np.uint8) for c in ("front", "side", "wrist")},
           "agent_pos": np.arange(9, dtype=np.float32)}
    b = lerobot_batch(obs, "pick it")
    assert b["observation.images.wrist"].shape == (1, 3, 256, 256) and b["observation.images.front"].max() == 1.0
    assert b["observation.state"].shape == (1, 9) and b["task"] == ["pick it"]


def test_loop_config_rejects_bad_values():
    with pytest.raises(ValueError, match="n_action_steps"):
        LoopConfig(n_action_steps=11)
    with pytest.raises(ValueError, match="latency_steps"):
        LoopConfig(latency_steps=-1)
    with pytest.raises(ValueError, match="base_gripper"):
        LoopConfig(base_gripper="binary")


@pytest.mark.parametrize("latency", [0, 2])
def test_base_gripper_decision_changes_only_the_gripper_of_the_base_arm(env_cache, latency):
    """The control arm (``base_gripper="hysteresis"``): the base's own chunk, its gripper a decision carried across
    chunks (and holds); the arm moves exactly as the raw base's (a random base ignores the state)."""
    env = env_cache("base-1", render_images=False, max_steps=40)
    raw = run_episode(env, RandomPolicy(), SEED, LoopConfig(latency_steps=latency))
    dec = run_episode(env, RandomPolicy(), SEED, LoopConfig(latency_steps=latency, base_gripper="hysteresis"))
    assert raw.steps == dec.steps == 40
    np.testing.assert_array_equal(dec.actions[:, :6], raw.actions[:, :6])
    assert set(np.unique(dec.actions[:, 6])) <= {0.0, 1.0} and len(np.unique(raw.actions[:, 6])) > 10
    # the holds repeat the last executed command, a decision in one arm and a raw value in the other, so the
    # decisions are those of the executed commands, holds left out, in order
    moving = np.abs(raw.actions[:, :6]).sum(axis=1) > 0
    want = decide_gripper(raw.actions[moving, 6], closed=False)
    np.testing.assert_array_equal(dec.actions[moving, 6], want)


def test_eval_inputs_on_a_replayed_demonstration_equal_the_training_sample(tmp_path_factory):
    """Diagnostic (a): replaying a recorded episode through the closed loop's own pieces (FrameHistory with the
    checkpoint's stride, the env's state, the live reactive base) gives DynaWM the training sample's inputs:
    state and base chunk exactly, pixels within the video codec's error."""
    from dynagrasp_data.cache.job import CacheConfig, run_cache
    from dynagrasp_data.datasets import dataset_refs, episode_seeds
    from dynagrasp_data.features import ACTION, OBS_STATE
    from dynagrasp_data.model.data import BASE_CHUNK, VIDEO, WindowDataset, open_sources
    from dynagrasp_data.sim.env import make_env
    from tests.model.test_data import TASK, build_tiny

    root, _ = build_tiny(tmp_path_factory.getbasetemp() / "dynawm-tiny")
    store = run_cache(CacheConfig(vla="reactive", ckpt="fine", root=root, tasks=[TASK],
                                  out=tmp_path_factory.mktemp("fine"), rows_per_shard=64)).store
    src = open_sources(dataset_refs(root, [TASK]), store, "reactive", "fine", val_fraction=0.0)
    stride = 3
    data = WindowDataset.from_sources(src, "train", stride=stride)
    ep = 1
    rows = {int(t): k for k, (_, _, e, t) in enumerate(src.train) if e == ep}
    _, handles = data._open()
    h = handles[src.store_ids[0]]
    actions = h.low[ACTION][h.start[ep]:h.start[ep] + h.length[ep]]  # what the expert executed
    env = make_env(TASK)
    obs, info = env.reset(seed=episode_seeds(root / TASK)[ep])
    base = ReactivePolicy(0.0)
    base.reset(env, 0)
    history = FrameHistory(5, stride)
    history.reset(obs)
    checked = 0
    for t in range(len(rows)):
        if t in (0, 7, 20, len(rows) - 1):
            item = data[rows[t]]
            np.testing.assert_array_equal(obs["agent_pos"], item[OBS_STATE].numpy())
            np.testing.assert_array_equal(base.chunk(env, obs, info)[0], item[BASE_CHUNK].numpy())
            live, train = history.video()[0].astype(np.float32), item[VIDEO].numpy().astype(np.float32)
            assert live.shape == train.shape == (3, 5, 3, 256, 256)
            err = np.abs(live - train)
            assert err.mean() < 3.0 and np.percentile(err, 99) < 24, (t, err.mean(), np.percentile(err, 99))  # h264
            if t:  # the check can fail: the window one frame off is further from the live one than the codec error
                off = np.abs(live - data[rows[t - 1]][VIDEO].numpy().astype(np.float32)).mean()
                assert off > err.mean(), (t, off, err.mean())
            checked += 1
        obs, _, _, _, info = env.step(actions[t])
        history.push(obs)
    assert checked == 4

