"""The written datasets: loadable by lerobot with history/chunk windows, sidecar, several tasks as one."""

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dynagrasp_data.collect.recorder import dataset_features, load_training_set
from dynagrasp_data.features import ACTION, ACTION_NAMES, CAMERAS, OBS_IMAGES, OBS_STATE, STATE_NAMES
from tests.helpers import DELTA_ACT, DELTA_CAM, sidecar


def windows():
    return {**{OBS_IMAGES[c]: DELTA_CAM for c in CAMERAS}, ACTION: DELTA_ACT}


def test_loads_with_history_and_action_chunk(tiny_base_root):
    ds = LeRobotDataset("dynagrasp/base-2", root=tiny_base_root / "base-2", delta_timestamps=windows())
    assert ds.num_episodes == 2 and ds.fps == 30
    assert ds.meta.features[OBS_STATE]["names"] == list(STATE_NAMES)
    assert ds.meta.features[ACTION]["names"] == list(ACTION_NAMES)
    lengths = [e["length"] for e in sidecar(tiny_base_root / "base-2")["episodes"]]
    assert len(ds) == sum(lengths)

    first = ds[0]  # frame 0 of episode 0: the 4 past frames are padding
    for cam in CAMERAS:
        assert first[OBS_IMAGES[cam]].shape == (5, 3, 256, 256)
        assert first[OBS_IMAGES[cam]].dtype == torch.float32
        assert first[f"{OBS_IMAGES[cam]}_is_pad"].tolist() == [True] * 4 + [False]
    assert first[ACTION].shape == (10, 7) and not first["action_is_pad"].any()
    assert first[OBS_STATE].shape == (9,)
    assert first["task"] == "pick up the moving red ball and lift it"

    last = ds[lengths[0] - 3]  # 3 frames before the end of episode 0: 7 of 10 actions are padding
    assert last["action_is_pad"].tolist() == [False] * 3 + [True] * 7
    assert not last[f"{OBS_IMAGES['front']}_is_pad"].any()
    # Decoded frames are real images that change over the window (the arm and the ball move).
    clip = last[OBS_IMAGES["front"]]
    assert 0.0 <= clip.min() and clip.max() <= 1.0 and clip.std() > 0.05
    assert (clip[-1] - clip[0]).abs().max() > 0.1


def test_video_frames_match_what_the_env_rendered(tiny_base_root):
    from dynagrasp_data.sim.env import make_env

    meta = sidecar(tiny_base_root / "base-2")["episodes"][1]
    ds = LeRobotDataset("dynagrasp/base-2", root=tiny_base_root / "base-2")
    env = make_env("base-2")
    obs, _ = env.reset(seed=meta["seed"])
    item = ds[meta["length"]]  # first frame of episode 1
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 0
    for cam in CAMERAS:
        rendered = torch.from_numpy(obs["pixels"][cam]).permute(2, 0, 1).float() / 255
        assert (item[OBS_IMAGES[cam]] - rendered).abs().mean() < 0.03  # lossy h264, same picture
    np.testing.assert_array_equal(item[OBS_STATE].numpy(), obs["agent_pos"])
    env.close()


def test_sidecar_records_seeds_speeds_and_events(tiny_base_root):
    sc = sidecar(tiny_base_root / "base-2")
    assert sc["task"] == "base-2" and sc["family"] == "base" and sc["vcodec"] == "h264"
    assert sc["seed_ranges"]["collection"][1] <= sc["seed_ranges"]["validation"][0]
    assert sc["seed_ranges"]["validation"][1] <= sc["seed_ranges"]["development"][0] < sc["seed_ranges"]["test"][0]
    eps = sc["episodes"]
    assert [e["episode_index"] for e in eps] == [0, 1]
    seeds = [e["seed"] for e in eps] + [f["seed"] for f in sc["failed"]]
    assert sorted(seeds) == list(range(len(seeds)))  # seeds tried in order from 0, each once
    for e in eps:
        assert e["source"] == "scripted" and e["length"] > 10
        assert len(e["target_speeds"]) == 1 and 0.06 <= e["target_speeds"][0] <= 0.09  # base-2's speed range
        assert e["rebounds_before_contact"] == [0]  # nothing to bounce off in the base family
        assert 0 < e["first_contact_step"] < e["length"]


def test_several_tasks_as_one_training_set(tiny_base_root):
    multi = load_training_set(tiny_base_root, "base", delta_timestamps=windows())
    singles = [LeRobotDataset(f"dynagrasp/{t}", root=tiny_base_root / t) for t in ("base-1", "base-2")]
    assert multi.repo_ids == ["base-1", "base-2"]
    assert len(multi) == sum(len(s) for s in singles) and multi.num_episodes == 4
    a, b = multi[0], multi[len(singles[0])]
    assert int(a["dataset_index"]) == 0 and int(b["dataset_index"]) == 1
    assert a[OBS_IMAGES["wrist"]].shape == (5, 3, 256, 256) and b[ACTION].shape == (10, 7)
    assert set(multi.stats) >= set(dataset_features())
    with pytest.raises(FileNotFoundError, match="speed-1"):
        load_training_set(tiny_base_root, ["base-1", "speed-1"])


def test_tasks_merge_into_one_dataset_for_lerobot_train(tiny_base_root, tmp_path):
    """lerobot-train takes one dataset: lerobot's aggregation merges ours (several files per task) into one."""
    from lerobot.datasets.aggregate import aggregate_datasets

    tasks = ["base-1", "base-2"]
    aggregate_datasets(
        [f"dynagrasp/{t}" for t in tasks], "dynagrasp/merged", roots=[tiny_base_root / t for t in tasks],
        aggr_root=tmp_path / "merged",
    )
    merged = LeRobotDataset("dynagrasp/merged", root=tmp_path / "merged", delta_timestamps=windows())
    singles = [LeRobotDataset(f"dynagrasp/{t}", root=tiny_base_root / t) for t in tasks]
    assert merged.num_episodes == 4 and len(merged) == sum(len(s) for s in singles)
    item = merged[len(merged) - 1]
    assert item[OBS_IMAGES["front"]].shape == (5, 3, 256, 256) and item["action_is_pad"][1:].all()
    assert {merged[0]["task"], item["task"]} == {"pick up the moving red ball and lift it"}


def test_fingerprint_is_the_content_not_the_file_layout(tiny_base_root, tmp_path):
    """The same seeds collected in one write session (one file per kind) and committed episode by episode (a file
    each) hold the same rows: one fingerprint, so a store or a run made from either resumes on the other. A changed
    value in one row changes it."""
    import pyarrow.parquet as pq

    from dynagrasp_data.collect.runner import CollectConfig, collect
    from dynagrasp_data.datasets import dataset_fingerprint

    each = tiny_base_root / "base-1"  # commit_every_s=0: a session per episode
    collect(CollectConfig(tasks=["base-1"], episodes=2, root=tmp_path, workers=1, commit_every_s=1e9))
    once = tmp_path / "base-1"
    files = lambda d: sorted(p.relative_to(d) for p in (d / "data").rglob("*.parquet"))  # noqa: E731
    assert files(each) != files(once)  # two layouts
    assert dataset_fingerprint(each) == dataset_fingerprint(once)

    f = (once / "data").rglob("*.parquet").__next__()
    rows = pq.read_table(f).to_pydict()
    rows[OBS_STATE][5] = [x + 1e-3 for x in rows[OBS_STATE][5]]
    pq.write_table(pq.read_table(f).from_pydict(rows, schema=pq.read_schema(f)), f)
    assert dataset_fingerprint(each) != dataset_fingerprint(once)
