"""Datasets after LeRobot's own edit tools (the real ``lerobot-edit-dataset``): delete_episodes, split and merge drop
our sidecar, and the per-episode columns carry what the jobs need; ``split-tasks`` lays a merge out per task."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from dynagrasp_data.collect.runner import CollectConfig, collect
from dynagrasp_data.datasets import (
    EpisodeFactsError,
    check_dataset,
    episode_records,
    episode_seeds,
    read_sidecar,
    task_code,
)
from dynagrasp_data.features import EPISODE_COLUMNS, EPISODE_SEED
from dynagrasp_data.stores.chunks import ChunkStore

runner = CliRunner()
EDIT = str(Path(sys.executable).parent / "lerobot-edit-dataset")


def out(r) -> str:
    return " ".join(r.output.split())


def edit(*args: str) -> None:
    """Run LeRobot's own CLI, offline."""
    r = subprocess.run([EDIT, *args], capture_output=True, text=True, env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr[-2000:]


def chunks(root: Path, task: str, out_dir: Path) -> np.ndarray:
    """The reactive fine base's cached chunks of ``<root>/<task>`` (it replays each episode from its seed; fine has no
    observation noise, whose draws are keyed by the episode's index)."""
    r = runner.invoke(app, ["cache-chunks", "--vla", "reactive", "--ckpt", "fine", "--root", str(root), "--task", task,
                            "--out", str(out_dir)])
    assert r.exit_code == 0, r.output
    store = ChunkStore.open(out_dir)
    return store.read(np.arange(store.num_rows))


def test_collected_episodes_carry_their_facts_as_columns(tiny_base_root):
    ds = tiny_base_root / "base-1"
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert set(EPISODE_COLUMNS) <= set(info["features"])
    side = read_sidecar(ds)["episodes"]
    (tmp := ds.parent.parent / "no-sidecar").mkdir(exist_ok=True)
    shutil.copytree(ds, tmp / "base-1", dirs_exist_ok=True)
    (tmp / "base-1" / "meta" / "dynagrasp.json").unlink()
    from_columns = episode_records(tmp / "base-1")
    assert [r["seed"] for r in from_columns] == [r["seed"] for r in side]
    assert [r["length"] for r in from_columns] == [r["length"] for r in side]
    assert [r["source"] for r in from_columns] == [r["source"] for r in side]
    assert [r["instruction"] for r in from_columns] == [r["instruction"] for r in side]
    assert [r["target_speeds"] for r in from_columns] == [r["target_speeds"] for r in side]
    assert {r["task"] for r in from_columns} == {"base-1"}
    assert check_dataset(tmp / "base-1") == []


def test_delete_episodes_keeps_seeds_and_the_jobs_run(tiny_base_root, tmp_path):
    src = tiny_base_root / "base-1"
    edit("--repo_id", "dynagrasp/base-1", "--root", str(src), "--new_repo_id", "dynagrasp/base-1",
         "--new_root", str(tmp_path / "del" / "base-1"), "--operation.type", "delete_episodes",
         "--operation.episode_indices", "[0]")
    ds = tmp_path / "del" / "base-1"
    assert read_sidecar(ds) is None  # LeRobot writes its own metadata only
    assert check_dataset(ds, decode=True) == []
    assert episode_seeds(ds) == episode_seeds(src)[1:]
    r = runner.invoke(app, ["verify", str(tmp_path / "del")])
    assert r.exit_code == 0 and "intact" in out(r)
    # the reactive base replays the remaining episode from its seed: its chunks are the original's second episode's
    edited = chunks(tmp_path / "del", "base-1", tmp_path / "c-del.zarr")
    whole = chunks(tiny_base_root, "base-1", tmp_path / "c-all.zarr")
    assert np.array_equal(edited, whole[-len(edited):])
    r = runner.invoke(app, ["train", "--vla", "reactive", "--ckpt", "fine", "--root", str(tmp_path / "del"),
                            "--task", "base-1", "--cache", str(tmp_path / "c-del.zarr"), "--size", "debug", "--steps",
                            "2", "--batch-size", "2", "--val-every", "2", "--save-every", "2", "--num-workers", "0",
                            "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output


@pytest.mark.slow
def test_merge_is_laid_out_per_task_by_split_tasks(tiny_base_root, tmp_path):
    edit("--new_repo_id", "dynagrasp/merged", "--new_root", str(tmp_path / "merged"), "--operation.type", "merge",
         "--operation.repo_ids", "['dynagrasp/base-1', 'dynagrasp/base-2']",
         "--operation.roots", f"['{tiny_base_root / 'base-1'}', '{tiny_base_root / 'base-2'}']")
    merged = tmp_path / "merged"
    problems = check_dataset(merged)
    assert len(problems) == 1 and "holds 2 tasks (base-1, base-2)" in problems[0].what
    assert "split-tasks" in problems[0].fix
    r = runner.invoke(app, ["split-tasks", str(merged), "--root", str(tmp_path / "laid")])
    assert r.exit_code == 0, r.output
    for task in ("base-1", "base-2"):
        ds = tmp_path / "laid" / task
        assert check_dataset(ds, decode=True) == []
        side, orig = read_sidecar(ds), read_sidecar(tiny_base_root / task)
        assert side["task"] == task and [e["seed"] for e in side["episodes"]] == [e["seed"] for e in orig["episodes"]]
        assert side["content"]  # verify --full checks the laid-out files' hashes
    r = runner.invoke(app, ["verify", str(tmp_path / "laid"), "--full"])
    assert r.exit_code == 0 and "intact" in out(r)
    assert np.array_equal(chunks(tmp_path / "laid", "base-2", tmp_path / "c1.zarr"),
                          chunks(tiny_base_root, "base-2", tmp_path / "c2.zarr"))
    # a second lay-out into the same root is refused and changes nothing
    before = sorted(p.as_posix() for p in (tmp_path / "laid").rglob("*"))
    r = runner.invoke(app, ["split-tasks", str(merged), "--root", str(tmp_path / "laid")])
    assert r.exit_code == 2 and "already exist" in out(r)
    assert sorted(p.as_posix() for p in (tmp_path / "laid").rglob("*")) == before
    # collect appends to a laid-out dataset as to its own
    rep = collect(CollectConfig(tasks=["base-1"], episodes=3, root=tmp_path / "laid", workers=1))
    assert rep.tasks[0].saved == 3 and check_dataset(tmp_path / "laid" / "base-1") == []


@pytest.mark.slow
def test_split_names_the_task_and_the_fix(tiny_base_root, tmp_path):
    edit("--repo_id", "dynagrasp/base-2", "--root", str(tiny_base_root / "base-2"), "--new_root", str(tmp_path / "s"),
         "--operation.type", "split", "--operation.splits", '{"train": [0], "val": [1]}')
    problems = check_dataset(tmp_path / "s" / "train")
    assert len(problems) == 1 and "holds task base-2" in problems[0].what
    assert str(tmp_path / "s" / "base-2") in problems[0].fix
    (tmp_path / "s" / "train").rename(tmp_path / "s" / "base-2")
    assert check_dataset(tmp_path / "s" / "base-2") == []
    assert episode_seeds(tmp_path / "s" / "base-2") == episode_seeds(tiny_base_root / "base-2")[:1]


def test_a_dataset_without_seeds_anywhere_is_named_not_guessed(tiny_base_root, tmp_path):
    """A dataset collected before the columns existed, after an edit tool: its seeds are nowhere, and every reader
    says so (a guessed seed would replay another episode)."""
    edit("--repo_id", "dynagrasp/base-1", "--root", str(tiny_base_root / "base-1"), "--new_repo_id",
         "dynagrasp/base-1", "--new_root", str(tmp_path / "old" / "base-1"), "--operation.type", "remove_feature",
         "--operation.feature_names", str(list(EPISODE_COLUMNS)))
    ds = tmp_path / "old" / "base-1"
    problems = check_dataset(ds)
    assert len(problems) == 1 and "seeds are unknown" in problems[0].what
    with pytest.raises(EpisodeFactsError, match="recorded nowhere"):
        episode_seeds(ds)
    r = runner.invoke(app, ["cache-chunks", "--vla", "reactive", "--ckpt", "coarse", "--root", str(tmp_path / "old"),
                            "--task", "base-1", "--out", str(tmp_path / "c.zarr")])
    assert r.exit_code == 2 and "seeds are unknown" in out(r)
    r = runner.invoke(app, ["split-tasks", str(ds), "--root", str(tmp_path / "laid")])
    assert r.exit_code == 2 and "no dynagrasp.* columns" in out(r) and not (tmp_path / "laid").exists()


def test_task_codes_are_distinct_and_stable():
    from dynagrasp_data.sim.tasks import task_names

    codes = [task_code(t) for t in task_names()]
    assert len(set(codes)) == len(codes) == 32
    assert task_code("base-1") == 382602595  # crc32("base-1"): a dataset's column must mean the same task forever
    assert EPISODE_SEED in EPISODE_COLUMNS
