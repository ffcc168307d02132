"""DynaWM training samples: shapes, padding at the episode's start and end, rows vs the store, the split, sampling."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from dynagrasp_data.datasets import dataset_refs
from dynagrasp_data.features import ACTION, CAMERAS, OBS_IMAGES, OBS_STATE
from dynagrasp_data.model.data import (
    ACTION_IS_PAD,
    BASE_CHUNK,
    VIDEO,
    VIDEO_IS_PAD,
    StepBatchSampler,
    WindowDataset,
    open_sources,
    split_episodes,
)
from dynagrasp_data.stores.chunks import ChunkStore, StoreMismatchError

TASK = "base-2"


def build_tiny(base: Path) -> tuple[Path, Path]:
    """Two scripted episodes of base-2 (~150 frames) and their reactive-coarse chunk store, built once per session
    under ``base`` (collecting and caching are both no-ops when the data is already there)."""
    from dynagrasp_data.cache.job import CacheConfig, run_cache
    from dynagrasp_data.collect.runner import CollectConfig, collect

    root, store = base / "data", base / "caches" / "reactive-coarse.zarr"
    collect(CollectConfig(tasks=[TASK], episodes=2, root=root, commit_every_s=0))
    run_cache(CacheConfig(vla="reactive", ckpt="coarse", root=root, tasks=[TASK], out=store, rows_per_shard=64))
    return root, store


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    return build_tiny(tmp_path_factory.getbasetemp() / "dynawm-tiny")


@pytest.fixture(scope="session")
def sources(tiny):
    root, store = tiny
    return open_sources(dataset_refs(root, [TASK]), store, "reactive", "coarse", val_fraction=0.5)


def _reference(root: Path, delta_timestamps=None):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"dynagrasp/{TASK}", root=root / TASK, delta_timestamps=delta_timestamps, return_uint8=True)


def _all_rows(sources) -> np.ndarray:
    return np.concatenate([sources.train, sources.val])


def test_sample_shapes_and_padding_at_episode_start_and_end(tiny, sources):
    root, _ = tiny
    table = _all_rows(sources)
    data = WindowDataset.from_sources(dataclasses.replace(sources, train=table), "train", vision=True)
    ep = int(table[0, 2])
    length = int((table[:, 2] == ep).sum())
    pos = {int(t): k for k, t in enumerate(table[:, 3]) if table[k, 2] == ep}
    picks = [0, 2, 4, length - 10, length - 9, length - 1]
    items = data.__getitems__([pos[t] for t in picks])
    plain = _reference(root)  # no delta_timestamps: one frame per index
    start = int(plain.meta.episodes["dataset_from_index"][ep])
    frame = {t: torch.stack([plain[start + t][OBS_IMAGES[c]] for c in CAMERAS]) for t in (0, 1, 2, length - 1)}
    actions = torch.stack([plain[start + t][ACTION] for t in range(length)])  # (T, 7)

    for t, item in zip(picks, items, strict=True):
        assert item[ACTION].shape == (10, 7) and item[ACTION].dtype == torch.float32
        assert item[BASE_CHUNK].shape == (10, 7) and item[OBS_STATE].shape == (9,)
        assert item[VIDEO].shape == (3, 5, 3, 256, 256) and item[VIDEO].dtype == torch.uint8
        assert int(item["frame_index"]) == t and int(item["episode_index"]) == ep
        # history: frames t-4 .. t, the missing ones before the start are the first frame, masked
        assert item[VIDEO_IS_PAD].tolist() == [t + k < 0 for k in range(-4, 1)]
        # actions: t .. t+9, past the end the last action repeated, masked
        n = min(10, length - t)
        assert item[ACTION_IS_PAD].tolist() == [k >= n for k in range(10)]
        assert torch.equal(item[ACTION][:n], actions[t:t + n])
        assert torch.equal(item[ACTION][n:], actions[-1:].expand(10 - n, -1))
    at0, at2, last = items[0], items[1], items[-1]
    assert all(torch.equal(at0[VIDEO][:, k], frame[0]) for k in range(5))  # all five are frame 0
    assert torch.equal(at2[VIDEO][:, 0], frame[0]) and torch.equal(at2[VIDEO][:, 1], frame[0])
    assert torch.equal(at2[VIDEO][:, 3], frame[1]) and torch.equal(at2[VIDEO][:, 4], frame[2])
    assert torch.equal(last[VIDEO][:, 4], frame[length - 1]) and not last[VIDEO_IS_PAD].any()
    assert not torch.equal(frame[0], frame[length - 1])  # the scene moves: the checks above can fail


@pytest.mark.parametrize("stride", [1, 3])
def test_frame_cache_windows_equal_the_video_windows_resized(tiny, sources, tmp_path_factory, stride):
    """Same samples, same tensors: the frame-cache path gives the video path's windows (decoded by lerobot with
    ``delta_timestamps``), resized as the encoder resizes them, for the paper's stride and a wider one."""
    from dynagrasp_data.stores.frames import FramesConfig, resize_frames, run_cache_frames

    root, _ = tiny
    frames = run_cache_frames(FramesConfig(size=32, root=root, tasks=[TASK],
                                           out=tmp_path_factory.getbasetemp() / "frames-32")).store
    table = _all_rows(sources)
    picks = [0, 1, 5, 13, 40, len(table) - 1]
    video = WindowDataset.from_sources(dataclasses.replace(sources, train=table), "train", stride=stride)
    cached = WindowDataset.from_sources(dataclasses.replace(sources, train=table), "train", frames=frames, stride=stride)
    for a, b in zip(video.__getitems__(picks), cached.__getitems__(picks), strict=True):
        assert b[VIDEO].shape == (3, 5, 3, 32, 32) and b[VIDEO].dtype == torch.uint8
        want = resize_frames(a[VIDEO].flatten(0, 1), 32).reshape(3, 5, 3, 32, 32)
        np.testing.assert_array_equal(b[VIDEO].numpy(), want)
        assert torch.equal(a[VIDEO_IS_PAD], b[VIDEO_IS_PAD])
        assert all(torch.equal(a[k], b[k]) for k in (ACTION, BASE_CHUNK, OBS_STATE, ACTION_IS_PAD, "row"))
    t = int(table[picks[2], 3])
    assert cached[picks[2]][VIDEO_IS_PAD].tolist() == [t + k * stride < 0 for k in range(-4, 1)]
    if stride == 1:  # a spawned DataLoader worker builds the batch in shared memory: the same batch arrives
        from dynagrasp_data.model.train import BatchLoader, _Batches, _collate

        loader = BatchLoader(torch.utils.data.DataLoader(_Batches(cached), batch_sampler=[picks], num_workers=1,
                                                         collate_fn=_collate, multiprocessing_context="spawn"))
        got, want = next(iter(loader)), cached.batch(picks)
        assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)


def test_latency_targets_start_k_steps_later_and_catch_up_the_held_motion(tiny, sources):
    table = _all_rows(sources)
    now = WindowDataset.from_sources(dataclasses.replace(sources, train=table), "train", vision=False)
    late = WindowDataset.from_sources(dataclasses.replace(sources, train=table), "train", vision=False, latency=3)
    ep = int(table[0, 2])
    pos = {int(t): k for k, t in enumerate(table[:, 3]) if table[k, 2] == ep}
    a = torch.stack([now[pos[t]][ACTION][0] for t in range(len(pos))])  # (T, 7) the episode's actions
    for t in (0, 11, len(pos) - 12, len(pos) - 2):
        item = late[pos[t]]
        j = min(t + 3, len(pos) - 1)
        n = min(10, len(pos) - j)
        want = a[j:j + n].clone()
        want[:, :6] += a[t:j, :6].sum(0) / n
        torch.testing.assert_close(item[ACTION][:n], want)
        assert item[ACTION_IS_PAD].tolist() == [k >= n for k in range(10)]
        torch.testing.assert_close(item[ACTION][:n, :3].sum(0), a[t:j + n, :3].sum(0))  # same total motion
        assert torch.equal(item[OBS_STATE], now[pos[t]][OBS_STATE]) and torch.equal(item[BASE_CHUNK], now[pos[t]][BASE_CHUNK])


def test_action_window_matches_lerobot_delta_timestamps(tiny, sources):
    """The fast action slice (used without video too) equals lerobot's own ``delta_timestamps`` window."""
    root, _ = tiny
    table = _all_rows(sources)
    data = WindowDataset.from_sources(dataclasses.replace(sources, train=table), "train", vision=False)
    ref = _reference(root, {ACTION: [k / 30 for k in range(10)]})
    for k in np.linspace(0, len(table) - 1, 25).round().astype(int):
        item = data[int(k)]
        want = ref[int(ref.meta.episodes["dataset_from_index"][int(table[k, 2])] + table[k, 3])]
        assert VIDEO not in item
        assert torch.equal(item[ACTION], want[ACTION]) and torch.equal(item[ACTION_IS_PAD], want["action_is_pad"])
        assert torch.equal(item[OBS_STATE], want[OBS_STATE])


def test_rows_map_to_the_store_index_and_chunks(tiny, sources):
    _, store_path = tiny
    store = ChunkStore.open(store_path)
    table = _all_rows(sources)
    assert sorted(table[:, 0].tolist()) == list(range(store.num_rows))  # every row exactly once
    index, chunks = store.index(), store.read(slice(None))
    data = WindowDataset.from_sources(dataclasses.replace(sources, train=table), "train", vision=False)
    rng = np.random.default_rng(0)
    picks = rng.choice(len(table), size=40, replace=False).tolist()
    for item in data.__getitems__(picks):  # one Zarr selection for the batch, unsorted rows
        r = int(item["row"])
        assert tuple(index[r]) == (int(item["dataset_index"]), int(item["episode_index"]), int(item["frame_index"]))
        assert np.array_equal(item[BASE_CHUNK].numpy(), chunks[r])


def test_split_is_by_episode_and_deterministic(sources):
    split = sources.split[TASK]
    assert split == {"train": [1], "val": [0]} or split == {"train": [0], "val": [1]}
    assert set(sources.train[:, 2]) == set(split["train"]) and set(sources.val[:, 2]) == set(split["val"])
    names, counts = ["base-1", "speed-3", "obstacle-2"], [50, 50, 7]
    a = split_episodes(names, counts, 0.1, seed=0)
    assert a == split_episodes(names, counts, 0.1, seed=0)
    assert a["base-1"] == split_episodes(["base-1"], [50], 0.1, seed=0)["base-1"]  # independent of the other tasks
    assert [len(a[n]["val"]) for n in names] == [5, 5, 1]
    for n, c in zip(names, counts, strict=True):
        assert sorted(a[n]["train"] + a[n]["val"]) == list(range(c))
    assert split_episodes(names, counts, 0.1, seed=1) != a
    assert split_episodes(["x"], [1], 0.5)["x"] == {"train": [0], "val": []}  # never holds out the only episode
    assert split_episodes(["x"], [9], 0.0)["x"]["val"] == []
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(["x"], [9], 1.0)


def test_statistics_arrays_cover_the_valid_steps(sources):
    data = WindowDataset.from_sources(sources, "train", vision=False)
    base, actions, states = data.statistics_arrays()
    items = [data[i] for i in range(len(data))]
    assert base.shape == (len(data), 10, 7) and states.shape == (len(data), 9)
    order = np.argsort([int(it["row"]) for it in items], kind="stable")
    assert np.array_equal(np.stack([items[i][BASE_CHUNK].numpy() for i in order]), base)
    assert np.array_equal(np.stack([items[i][OBS_STATE].numpy() for i in order]), states)
    valid = np.concatenate([it[ACTION][~it[ACTION_IS_PAD]].numpy() for it in items])
    assert actions.shape == valid.shape and np.allclose(np.sort(actions, axis=0), np.sort(valid, axis=0))
    b, a, s = data.statistics_arrays(max_rows=16)
    assert len(b) == len(s) == 16 and 16 * 1 <= len(a) <= 16 * 10


def test_step_batch_sampler_resumes_and_splits_over_ranks():
    full = StepBatchSampler(37, 4, seed=3, total_steps=30)
    batches = list(full)
    assert len(batches) == 30 and all(len(b) == 4 for b in batches)
    first = sum(batches[:9], [])  # 36 of the first epoch's 37: no sample twice
    assert len(set(first)) == 36 and set(first) <= set(range(37))
    assert set(first + batches[9][:1]) == set(range(37))
    assert list(StepBatchSampler(37, 4, seed=3, total_steps=30, start_step=12)) == batches[12:]
    assert list(StepBatchSampler(37, 4, seed=4, total_steps=30)) != batches
    ranks = [list(StepBatchSampler(37, 2, seed=3, total_steps=30, rank=r, world_size=2)) for r in (0, 1)]
    assert [a + b for a, b in zip(*ranks, strict=True)] == batches  # the ranks split each global batch


def test_refuses_a_store_that_does_not_match(tiny, tmp_path):
    root, store = tiny
    refs = dataset_refs(root, [TASK])
    with pytest.raises(StoreMismatchError, match="policy name: store has 'reactive', expected 'act'") as e:
        open_sources(refs, store, "act", "coarse", 0.5)
    # the hint is the whole command that rebuilds this store from these datasets
    assert (f"`dynagrasp cache-chunks --vla act --ckpt coarse --root {root} --task {TASK} --out {store} --overwrite`"
            in str(e.value))
    changed = [dataclasses.replace(refs[0], fingerprint="0" * 64)]
    with pytest.raises(StoreMismatchError, match=f"dataset {TASK} fingerprint"):
        open_sources(changed, store, "reactive", "coarse", 0.5)
    fewer = [dataclasses.replace(refs[0], episode_lengths=refs[0].episode_lengths[:1])]
    with pytest.raises(StoreMismatchError, match="episodes: store has 2, expected 1"):
        open_sources(fewer, store, "reactive", "coarse", 0.5)
    other = [dataclasses.replace(refs[0], name="base-3")]
    with pytest.raises(StoreMismatchError, match="no chunks for dataset 'base-3'"):
        open_sources(other, store, "reactive", "coarse", 0.5)
    prov = {"policy": {"name": "reactive", "ckpt": "coarse", "type": "reactive", "hash": "h"}}
    ChunkStore.create(tmp_path / "empty.zarr", refs, prov, rows_per_shard=64)  # nothing written yet
    with pytest.raises(StoreMismatchError, match="incomplete"):
        open_sources(refs, tmp_path / "empty.zarr", "reactive", "coarse", 0.5)
