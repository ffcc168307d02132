"""The ``perceived`` base: a perception net in front of a state policy, cached and evaluated through one path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynagrasp_data.features import CAMERAS, OBS_IMAGES, OBS_STATE, OBS_TARGET
from dynagrasp_data.policies import resolve_policy
from dynagrasp_data.policies.perceived import PerceivedStateBase, task_state
from tests.helpers import save_tiny_perceived, save_tiny_target_diffusion
from tests.policies.test_one_path import _OneRowStore, _replayed_env


def _seen(item):  # a recorded frame as the evaluation would have rendered it (uint8)
    return {"pixels": {c: (item[OBS_IMAGES[c]].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy() for c in CAMERAS},
            "agent_pos": item[OBS_STATE].numpy()}


def test_task_state_is_the_position_now_and_the_finite_difference_over_the_lag():
    now, before = np.array([0.50, 0.10, 0.30, -0.20]), np.array([0.47, 0.12, 0.30, -0.20])
    np.testing.assert_allclose(task_state(now, before, 10), [0.50, 0.10, 0.09, -0.06, 0.30, -0.20], atol=1e-6)


def test_the_cached_chunk_is_the_one_the_evaluation_computes_from_the_views_it_was_shown(tiny_root, tmp_path):
    """Caching reads the recorded frames t - 8, t - 4, t (lag 4); the evaluation perceives the observations the
    loop showed it: the same chunk for the same seed. What it is fed comes from the views (another view at t - 4
    changes the chunk), not from the simulator, and a frame it was not shown is an error."""
    from dynagrasp_data.datasets import dataset_refs

    policy = resolve_policy("perceived", "fine", policy_path=save_tiny_perceived(tmp_path / "p", 4)).build()
    assert isinstance(policy, PerceivedStateBase) and policy.needs_images and policy.frame_offsets == (-8, -4, 0)
    fed = []
    chunk_batch = policy.policy.chunk_batch
    policy.policy.chunk_batch = lambda b, seed=None, **kw: fed.append(b) or chunk_batch(b, seed, **kw)
    [(shard, cached)] = policy.cache_shards(dataset_refs(tiny_root, ["speed-1"]), _OneRowStore(25), [0],
                                            batch_size=1, num_workers=0, on_rows=lambda n: None)
    assert shard == 0 and cached.shape == (1, 10, 7)
    assert fed[0][OBS_STATE].shape == (1, 2, 9) and fed[0][OBS_TARGET].shape == (1, 2, 6)

    env, _, info, item = _replayed_env(tiny_root, "speed-1", 0, 25)
    frames = {t: _replayed_env(tiny_root, "speed-1", 0, t)[3] for t in (17, 21)}
    info = {**info, "instruction": item["task"]}
    policy.reset(env, 0)
    policy.observe(17, _seen(frames[17]))
    with pytest.raises(RuntimeError, match=r"steps \[21\] were not observed"):
        policy.chunk(env, _seen(item), info)
    policy.observe(21, _seen(frames[21]))
    torch.manual_seed(0)  # the cache seeds a batch by its first row (row 0)
    live = policy.chunk(env, _seen(item), info)
    np.testing.assert_allclose(cached, live, atol=1e-5)
    np.testing.assert_allclose(fed[0][OBS_TARGET], fed[-1][OBS_TARGET], atol=1e-5)
    policy.reset(env, 0)
    policy.observe(17, _seen(frames[17]))
    policy.observe(21, _seen(frames[17]))  # another view at t - 4: another perceived state, another chunk
    torch.manual_seed(0)
    assert not np.allclose(policy.chunk(env, _seen(item), info), live, atol=1e-4)


def test_a_checkpoint_without_both_parts_is_refused_naming_what_it_lacks(tmp_path):
    state_only = save_tiny_target_diffusion(tmp_path / "s", 4)
    with pytest.raises(FileNotFoundError, match="perception.json"):
        PerceivedStateBase(state_only)
    import json

    bad = save_tiny_perceived(tmp_path / "p", 4)
    cfg = json.loads((bad / "perception.json").read_text())
    (bad / "perception.json").write_text(json.dumps({**cfg, "lag": 5}))
    with pytest.raises(ValueError, match="t - 5 and t"):
        PerceivedStateBase(bad)


def test_a_views_only_net_ignores_the_state_and_a_checkpoint_from_before_the_field_reads_it(tmp_path):
    """``state_input: false`` in ``perception.json``: the robot state changes nothing (it is not an input); a config
    without the field (checkpoints made before it) loads the state-reading net it was saved as, and both round-trip."""
    import json

    from dynagrasp_data.policies.perceived import PERCEPTION_CONFIG, Perception

    views = torch.randint(0, 256, (2, 3, 3, 32, 32), dtype=torch.uint8)
    s0, s1 = np.zeros((2, 9), np.float32), np.full((2, 9), 3.0, np.float32)
    text = ["pick up the moving red ball and lift it"] * 2
    old = save_tiny_perceived(tmp_path / "old", 4)
    assert "state_input" not in json.loads((old / PERCEPTION_CONFIG).read_text())
    reads = Perception.load(old)
    assert reads.net.state_input and not np.allclose(reads(views, s0, text).pos, reads(views, s1, text).pos, atol=1e-4)

    cfg = {**reads.config, "state_input": False}
    torch.manual_seed(0)
    Perception(Perception.make_net(cfg), cfg).save(tmp_path / "old")
    blind = Perception.load(old)
    assert not blind.net.state_input and blind.net.head[0].in_features == 3 * 4 * 2 + len(cfg["vocab"])
    np.testing.assert_array_equal(blind(views, s0, text).pos, blind(views, s1, text).pos)
    assert not np.allclose(blind(views, s0, text).pos, blind(views.flip(-1), s0, text).pos, atol=1e-4)  # the views
    other = ["put the red ball in the blue basket"] * 2  # and the instruction's words
    assert not np.allclose(blind(views, s0, text).pos, blind(views, s0, other).pos, atol=1e-4)


def test_a_checkpoint_of_the_first_format_is_read_as_one_goal_never_placed(tmp_path):
    """``dynagrasp-perception/1``: a net of 4 outputs that reads no instruction: one goal slot, always present, never
    placed, so the state policy is fed that goal, as such checkpoints were evaluated."""
    import json

    from safetensors.torch import save_file

    from dynagrasp_data.policies.perceived import PERCEPTION_CONFIG, PERCEPTION_WEIGHTS, Perception, PerceptionNet

    path = save_tiny_perceived(tmp_path / "p", 4)
    cfg = json.loads((path / PERCEPTION_CONFIG).read_text())
    first = {k: v for k, v in cfg.items() if k not in ("goals", "vocab")} | {"format": "dynagrasp-perception/1"}
    (path / PERCEPTION_CONFIG).write_text(json.dumps(first))
    torch.manual_seed(0)
    net = PerceptionNet(keypoints=4, width=8, goals=1, flags=False)
    save_file(net.state_dict(), str(path / PERCEPTION_WEIGHTS))
    seen = Perception.load(path)(torch.randint(0, 256, (2, 3, 3, 32, 32), dtype=torch.uint8),
                                 np.zeros((2, 9), np.float32), ["a", "b"])
    assert seen.pos.shape == (2, 1, 4) and seen.present.all() and not seen.placed.any()
    (path / PERCEPTION_CONFIG).write_text(json.dumps({**cfg, "format": "dynagrasp-perception/9"}))
    with pytest.raises(ValueError, match="format 'dynagrasp-perception/9'"):
        Perception.load(path)


def test_the_state_policy_is_fed_the_goal_the_perceived_flags_choose_and_its_own_velocity():
    """At t - lag and at t, the first present goal not perceived placed; its velocity is the difference of *that*
    goal's positions, also at the moment the choice moves on to the next goal (never a jump between two objects)."""
    from dynagrasp_data.policies.perceived import Percept, chosen_goals, perceived_task_state

    assert chosen_goals(np.array([[False, False, False], [True, False, False], [True, True, False],
                                  [True, True, True]]), np.array([[1, 1, 0]] * 4, bool)).tolist() == [0, 1, 1, 1]
    assert chosen_goals(np.array([[True, False, False]]), np.array([[False, False, False]])).tolist() == [0]
    pos = np.zeros((1, 3, 3, 4), np.float32)  # frames t - 2 lag, t - lag, t; goal slots; x, y, basket x, y
    pos[0, :, 0, :2] = [[0.40, 0.0], [0.40, 0.0], [0.40, 0.0]]  # goal 0 lies still (in its basket)
    pos[0, :, 1, :2] = [[0.60, 0.10], [0.60, 0.13], [0.60, 0.16]]  # goal 1 moves +y at 0.09 m/s (lag 10)
    pos[0, :, :, 2:] = [[0.5, -0.3], [0.5, 0.3], [0.0, 0.0]]
    placed = np.array([[[False, False, False], [False, False, False], [True, False, False]]])  # placed at t
    present = np.ones((1, 3, 3), bool) & (np.arange(3) < 2)
    held = np.array([[[0.51, -0.31], [0.49, 0.31], [0.0, 0.0]]], np.float32)
    fed = perceived_task_state(Percept(pos, placed, present), 10, held)[0]  # (2, 6)
    np.testing.assert_allclose(fed[0], [0.40, 0.0, 0.0, 0.0, 0.51, -0.31], atol=1e-6)  # goal 0 at t - lag
    np.testing.assert_allclose(fed[1], [0.60, 0.16, 0.0, 0.09, 0.49, 0.31], atol=1e-6)  # goal 1 at t, its own motion


def test_a_binary_gripper_checkpoint_rounds_its_chunks_gripper_commands_and_nothing_else(tmp_path):
    """``gripper: binary`` in ``perception.json``: the chunk's gripper column is its raw one rounded at 0.5, the arm's
    six columns unchanged; without the field (checkpoints from before it) the raw commands."""
    import json

    from dynagrasp_data.policies.perceived import PERCEPTION_CONFIG

    path = save_tiny_perceived(tmp_path / "p", 4)
    rng = np.random.default_rng(0)
    pos, states = rng.normal(0.3, 0.1, (3, 2, 6)).astype(np.float32), rng.normal(0, 0.3, (3, 2, 9)).astype(np.float32)
    raw = PerceivedStateBase(path).chunks(pos, states, ["pick up the red ball"] * 3, seed=0)
    assert not np.isin(raw[..., 6], [0.0, 1.0]).all()
    cfg = json.loads((path / PERCEPTION_CONFIG).read_text())
    (path / PERCEPTION_CONFIG).write_text(json.dumps({**cfg, "gripper": "binary"}))
    binary = PerceivedStateBase(path).chunks(pos, states, ["pick up the red ball"] * 3, seed=0)
    np.testing.assert_array_equal(binary[..., :6], raw[..., :6])
    np.testing.assert_array_equal(binary[..., 6], (raw[..., 6] >= 0.5).astype(np.float32))
    (path / PERCEPTION_CONFIG).write_text(json.dumps({**cfg, "gripper": "half"}))
    with pytest.raises(ValueError, match="gripper 'half'"):
        PerceivedStateBase(path)


def test_a_held_basket_checkpoint_feeds_the_early_median_in_caching_and_evaluation_alike(tiny_root, tmp_path):
    """``basket: held``: the state policy reads, at every step, the median of the baskets perceived at the
    observations of steps 0..20 (the target still per frame). Caching takes them from the recorded frames 0, 5, ...,
    20: the cached chunk at frame 28 is the one the evaluation computes after observing those steps. A later view
    changes the target it reads, never the basket; an unknown mode is refused."""
    import json

    from dynagrasp_data.datasets import dataset_refs
    from dynagrasp_data.policies.perceived import BASKET_HOLD_FRAMES, PERCEPTION_CONFIG

    path = save_tiny_perceived(tmp_path / "p", 4)
    cfg = json.loads((path / PERCEPTION_CONFIG).read_text())
    (path / PERCEPTION_CONFIG).write_text(json.dumps({**cfg, "basket": "held"}))
    policy = resolve_policy("perceived", "fine", policy_path=path).build()
    assert policy.basket == "held" and BASKET_HOLD_FRAMES == (0, 5, 10, 15, 20)
    fed = []
    chunk_batch = policy.policy.chunk_batch
    policy.policy.chunk_batch = lambda b, seed=None, **kw: fed.append(b) or chunk_batch(b, seed, **kw)
    [(_, cached)] = policy.cache_shards(dataset_refs(tiny_root, ["speed-1"]), _OneRowStore(28), [0],
                                        batch_size=2, num_workers=0, on_rows=lambda n: None)

    env, _, info, item = _replayed_env(tiny_root, "speed-1", 0, 28)
    frames = {t: _replayed_env(tiny_root, "speed-1", 0, t)[3] for t in (*BASKET_HOLD_FRAMES, 24)}
    info = {**info, "instruction": item["task"]}
    policy.reset(env, 0)
    for t in sorted(frames):
        policy.observe(t, _seen(frames[t]))
    early = np.stack([policy.perception(_views(frames[t]), frames[t][OBS_STATE].numpy()[None], [item["task"]]).pos[0, 0, 2:]
                      for t in BASKET_HOLD_FRAMES])  # goal 0's, the one the checkpoint's flags choose
    torch.manual_seed(0)
    live = policy.chunk(env, _seen(item), info)
    np.testing.assert_allclose(cached, live, atol=1e-5)
    np.testing.assert_allclose(fed[0][OBS_TARGET], fed[-1][OBS_TARGET], atol=1e-5)  # cached and live: one input
    target = fed[-1][OBS_TARGET][0].numpy()  # (2, 6): x, y, vx, vy, basket x, y at t - 4 and t
    np.testing.assert_allclose(target[:, 4:], np.broadcast_to(np.median(early, axis=0), (2, 2)), atol=1e-5)
    assert np.ptp(early, axis=0).max() > 1e-4  # the five perceptions differ: the median is a choice among them

    policy.observe(32, _seen(frames[0]))  # a later, different view: the target it reads moves, the basket stays
    policy.observe(36, _seen(frames[5]))
    env.steps = 36
    policy.chunk(env, _seen(frames[10]), info)
    later = fed[-1][OBS_TARGET][0].numpy()
    np.testing.assert_allclose(later[:, 4:], target[:, 4:], atol=1e-6)
    assert not np.allclose(later[:, :2], target[:, :2], atol=1e-4)

    (path / PERCEPTION_CONFIG).write_text(json.dumps({**cfg, "basket": "first"}))
    with pytest.raises(ValueError, match="basket 'first'"):
        PerceivedStateBase(path)


def _views(item) -> torch.Tensor:  # (1, V, 3, H, W) uint8, as observe stacks a rendered observation
    return torch.stack([(item[OBS_IMAGES[c]] * 255).round().to(torch.uint8) for c in CAMERAS])[None]


def test_cache_chunks_of_a_held_basket_checkpoint_hold_the_early_median_per_episode(tiny_root, tmp_path, monkeypatch):
    """Through ``run_cache`` and the real chunk store: the held twin feeds its state policy one basket per episode
    from frame 20 on (the per-frame checkpoint's varies), the same as the per-frame one at an episode's first frame,
    and its chunks are those of the per-frame checkpoint there."""
    import json

    from dynagrasp_data.cache.job import CacheConfig, run_cache
    from dynagrasp_data.policies.perceived import PERCEPTION_CONFIG
    from dynagrasp_data.stores.chunks import ChunkStore

    per_frame = save_tiny_perceived(tmp_path / "per-frame", 4)
    held = save_tiny_perceived(tmp_path / "held", 4)
    cfg = json.loads((held / PERCEPTION_CONFIG).read_text())
    (held / PERCEPTION_CONFIG).write_text(json.dumps({**cfg, "basket": "held"}))
    fed: list[np.ndarray] = []
    chunks = PerceivedStateBase.chunks
    monkeypatch.setattr(PerceivedStateBase, "chunks",
                        lambda self, target, *a, **k: fed.append(target.copy()) or chunks(self, target, *a, **k))
    out, baskets = {}, {}
    for name, path in (("per-frame", per_frame), ("held", held)):
        fed.clear()
        res = run_cache(CacheConfig(vla="perceived", ckpt="fine", root=tiny_root, tasks=["speed-1"], policy_path=str(path),
                                    out=tmp_path / f"cache-{name}", batch_size=8))
        store = ChunkStore.open(res.store)
        out[name], index = store.group["chunks"][:], store.index()
        baskets[name] = np.concatenate(fed)[:, -1, 4:]  # (rows, 2): the basket the state policy read at t
    first, late = index[:, 2] == 0, index[:, 2] >= 20
    assert first.any() and late.any()
    np.testing.assert_allclose(out["per-frame"][first], out["held"][first], atol=1e-5)
    np.testing.assert_allclose(baskets["per-frame"][first], baskets["held"][first], atol=1e-6)
    for ep in np.unique(index[late, 1]):
        rows = late & (index[:, 1] == ep)
        assert np.ptp(baskets["held"][rows], axis=0).max() < 1e-6  # one basket per episode from frame 20 on
        assert np.ptp(baskets["per-frame"][rows], axis=0).max() > 1e-4  # per frame it moves
