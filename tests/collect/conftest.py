"""Tiny datasets built on the fly: a couple of short base-task episodes per task (~75 steps each)."""

import json
from pathlib import Path

import pytest

from dynagrasp_data.collect.runner import CollectConfig, collect

DELTA_CAM = [-k / 30 for k in range(4, -1, -1)]  # a 5-frame history ending now
DELTA_ACT = [k / 30 for k in range(10)]  # a 10-step action chunk starting now


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    """``<root>/base-1`` (2 episodes) and ``<root>/base-2`` (2 episodes), one scripted collection run."""
    root = tmp_path_factory.mktemp("collect") / "root"
    rep = collect(CollectConfig(tasks=["base-1", "base-2"], episodes=2, root=root, workers=1, commit_every_s=0))
    assert [t.saved for t in rep.tasks] == [2, 2]
    return root


def sidecar(ds_dir: Path) -> dict:
    return json.loads((ds_dir / "meta/dynagrasp.json").read_text())


def episode_arrays(ds_dir: Path) -> dict:
    """``{"state": [per-episode (T, 9) arrays], "action": [...], "seed": [...]}`` read from the parquet data."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"dynagrasp/{ds_dir.name}", root=ds_dir)
    hf = ds.hf_dataset.with_format("numpy")
    ep_index = np.asarray(hf["episode_index"])
    out = {"state": [], "action": [], "seed": [e["seed"] for e in sidecar(ds_dir)["episodes"]]}
    for e in range(ds.num_episodes):
        rows = np.flatnonzero(ep_index == e)
        out["state"].append(np.stack(hf["observation.state"])[rows])
        out["action"].append(np.stack(hf["action"])[rows])
    return out
