"""The collection job: determinism, replay, parallel == serial, crash safety, resume, failures, events."""

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dynagrasp_data.collect.recorder import JOURNAL, TaskStore, read_info
from dynagrasp_data.collect.rollout import run_episode
from dynagrasp_data.collect.runner import CollectConfig, collect
from dynagrasp_data.collect.workers import WorkerPool, collect_worker, make_spool
from dynagrasp_data.seeds import COLLECT_SEEDS, DEV_SEEDS, VALIDATION_SEEDS
from tests.helpers import check_progress, episode_arrays, sidecar

REPO = Path(__file__).resolve().parents[2]


def info_now(ds_dir: Path) -> dict | None:
    """``meta/info.json`` as a running writer left it (lerobot rewrites it in place: retry a torn read)."""
    for _ in range(50):
        try:
            return read_info(ds_dir)
        except json.JSONDecodeError:
            time.sleep(0.01)
    raise AssertionError("info.json never readable")


def assert_group_gone(pgid: int, timeout: float = 15.0) -> None:
    """Every process of the session ``pgid`` (a run, its workers, multiprocessing's helper) has exited."""
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    left = subprocess.run(["ps", "-o", "pid,stat,args", "-g", str(pgid)], capture_output=True, text=True).stdout
    raise AssertionError(f"processes left in group {pgid}:\n{left}")


def subprocess_env() -> dict:
    return {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def test_seed_ranges_are_disjoint_and_checked():
    assert COLLECT_SEEDS.stop <= VALIDATION_SEEDS.start and VALIDATION_SEEDS.stop <= DEV_SEEDS.start
    with pytest.raises(ValueError, match="collection range"):
        CollectConfig(tasks=["base-2"], seed_start=DEV_SEEDS.start)
    with pytest.raises(ValueError, match="workers"):
        CollectConfig(tasks=["base-2"], workers=0)
    with pytest.raises(ValueError, match="vcodec"):
        CollectConfig(tasks=["base-2"], vcodec="vp9")


def test_recorded_actions_replayed_open_loop_reproduce_the_episode(tiny_base_root):
    from dynagrasp_data.sim.env import make_env

    arrays = episode_arrays(tiny_base_root / "base-2")
    env = make_env("base-2")
    for seed, actions, states in zip(arrays["seed"], arrays["action"], arrays["state"], strict=True):
        obs, info = env.reset(seed=seed)
        successes = []
        for t, a in enumerate(actions):
            np.testing.assert_array_equal(obs["agent_pos"], states[t])  # bit-exact: same seed, same actions
            obs, _, terminated, truncated, info = env.step(a)
            successes.append(info["success"])
        assert successes[-1] and not any(successes[:-1])  # succeeds exactly at the recorded last step
    env.close()


def test_two_workers_write_the_same_episodes_as_one(tiny_base_root, tmp_path):
    # tiny_base_root was written by one worker; two workers share two tasks here (jobs of both are in flight).
    events = []
    collect(CollectConfig(tasks=["base-1", "base-2"], episodes=2, root=tmp_path, workers=2), on_event=events.append)
    start = check_progress(events, "collect")
    assert [t["task"] for t in start["tasks"]] == ["base-1", "base-2"] and (start["done"], start["total"]) == (0, 4)
    assert events[-1]["done"] == 4 and {e["task"] for e in events if e["event"] == "dispatched"} == {"base-1", "base-2"}
    last = {e["task"]: e for e in events if e["event"] == "task"}
    assert all(last[t]["saved"] == 2 and last[t]["attempts"] >= 2 and last[t]["steps"] > 0 for t in last)
    for task in ("base-1", "base-2"):
        serial, parallel = episode_arrays(tiny_base_root / task), episode_arrays(tmp_path / task)
        assert parallel["seed"] == serial["seed"]
        for key in ("state", "action"):
            assert len(parallel[key]) == len(serial[key]) == 2
            for a, b in zip(parallel[key], serial[key], strict=True):
                np.testing.assert_array_equal(a, b)
        assert sidecar(tmp_path / task)["episodes"] == sidecar(tiny_base_root / task)["episodes"]


def test_failed_attempts_are_recorded_not_written(tmp_path):
    # With a step limit too short to succeed, every attempt fails; the run gives up after max_failures.
    from dynagrasp_data.collect.experts import make_expert
    from dynagrasp_data.sim.env import make_env

    env = make_env("base-2", max_steps=5)
    ep = run_episode(env, make_expert(env), seed=3)
    assert not ep.success and ep.steps == 5 and ep.images is None
    store = TaskStore.open(tmp_path, "base-2")
    store.add_failure(ep)
    with pytest.raises(ValueError, match="only successful"):
        store.add(ep)
    store.close()
    assert sidecar(tmp_path / "base-2")["failed"] == [{"seed": 3, "steps": 5, "source": "scripted"}]
    assert read_info(tmp_path / "base-2")["total_episodes"] == 0
    # A later run continues after the last seed tried.
    rep = collect(CollectConfig(tasks=["base-2"], episodes=1, root=tmp_path, commit_every_s=0))
    assert sidecar(tmp_path / "base-2")["episodes"][0]["seed"] == 4 and rep.tasks[0].failed_total == 1


def test_obstacle_rebound_is_counted_before_contact():
    from dynagrasp_data.collect.experts import make_expert
    from dynagrasp_data.sim.env import make_env

    env = make_env("obstacle-2")  # a 45-degree deflector: the ball rebounds before it can be caught
    ep = run_episode(env, make_expert(env), seed=0)
    assert ep.success and ep.meta["rebounds_before_contact"] == [1]
    assert 0 < ep.meta["first_contact_step"] < ep.steps
    env.close()


CRASH_AFTER_SAVE = """
import os, pickle, sys
from dynagrasp_data.collect.recorder import TaskStore
store = TaskStore.open(sys.argv[1], "base-2", )
store.add(pickle.load(open(sys.argv[2], "rb")))  # saved by lerobot, not committed
os._exit(9)  # die without finalize or commit
"""


def test_interrupted_session_is_rolled_back(tiny_base_root, tmp_path):
    """A process that dies after lerobot saved an episode but before our commit leaves nothing behind."""
    import shutil

    from dynagrasp_data.collect.experts import make_expert
    from dynagrasp_data.sim.env import make_env

    shutil.copytree(tiny_base_root / "base-2", tmp_path / "base-2")
    env = make_env("base-2")
    ep = run_episode(env, make_expert(env), seed=2)
    (tmp_path / "ep.pkl").write_bytes(pickle.dumps(ep))
    before = sidecar(tmp_path / "base-2")
    r = subprocess.run([sys.executable, "-c", CRASH_AFTER_SAVE, str(tmp_path), str(tmp_path / "ep.pkl")], env=subprocess_env())
    assert r.returncode == 9
    assert (tmp_path / "base-2" / JOURNAL).is_dir() and read_info(tmp_path / "base-2")["total_episodes"] == 3
    with pytest.raises(Exception):  # noqa: B017 - lerobot's own failure on the half-written dataset
        LeRobotDataset("dynagrasp/base-2", root=tmp_path / "base-2")[0]

    store = TaskStore.open(tmp_path, "base-2")  # repairs
    assert not (tmp_path / "base-2" / JOURNAL).exists()
    assert len(store.episodes) == 2 and sidecar(tmp_path / "base-2") == before
    ds = LeRobotDataset("dynagrasp/base-2", root=tmp_path / "base-2")
    assert ds.num_episodes == 2 and len(ds) == sum(e["length"] for e in before["episodes"])
    store.add(ep)  # and it takes new episodes
    store.close()
    ds = LeRobotDataset("dynagrasp/base-2", root=tmp_path / "base-2")
    assert ds.num_episodes == 3 and ds[len(ds) - 1]["episode_index"] == 2


def _wait_for(cond, proc, timeout=120.0):
    t = time.monotonic()
    while not cond():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t < timeout, "timed out"
        time.sleep(0.05)


@pytest.mark.slow
def test_sigkill_mid_run_then_resume(tmp_path):
    root = tmp_path / "root"
    ds_dir = root / "base-2"
    cmd = [sys.executable, "-m", "cli.main", "collect", "--task", "base-2", "--episodes", "4", "--root", str(root)]

    def committed():
        p = ds_dir / "meta/dynagrasp.json"
        return len(json.loads(p.read_text())["episodes"]) if p.is_file() else 0

    def saved_not_committed():
        info = info_now(ds_dir)
        return (ds_dir / JOURNAL).is_dir() and info is not None and info["total_episodes"] > committed()

    # 1) Commit after every episode; SIGKILL once one is committed (the next one is in flight).
    p = subprocess.Popen(
        [*cmd, "--commit-every", "0"],
        cwd=REPO,
        env=subprocess_env(),
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    _wait_for(lambda: committed() >= 1, p)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    # 2) Never commit on time; SIGKILL once lerobot has saved an episode the sidecar does not have yet.
    p = subprocess.Popen(
        [*cmd, "--commit-every", "1000"],
        cwd=REPO,
        env=subprocess_env(),
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    _wait_for(saved_not_committed, p)
    n_committed = committed()
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert 1 <= n_committed < 4
    # 3) Resume to the end.
    r = subprocess.run(cmd, cwd=REPO, env=subprocess_env(), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert_group_gone(p.pid)  # the killed run's workers noticed and left
    sc = sidecar(ds_dir)
    seeds = [e["seed"] for e in sc["episodes"]]
    assert len(seeds) == 4 and len(set(seeds)) == 4
    assert sorted(seeds + [f["seed"] for f in sc["failed"]]) == list(range(len(seeds) + len(sc["failed"])))
    assert [e["episode_index"] for e in sc["episodes"]] == [0, 1, 2, 3]
    assert not (ds_dir / JOURNAL).exists() and {x.name for x in ds_dir.iterdir()} == {"meta", "data", "videos"}
    ds = LeRobotDataset("dynagrasp/base-2", root=ds_dir)
    assert ds.num_episodes == 4 and len(ds) == sum(e["length"] for e in sc["episodes"])
    assert ds[len(ds) - 1]["observation.images.side"].shape == (3, 256, 256)
    # ... and the episodes are the ones an uninterrupted run writes (seed by seed, frame by frame).
    fresh = tmp_path / "fresh"
    collect(CollectConfig(tasks=["base-2"], episodes=4, root=fresh))
    a, b = episode_arrays(ds_dir), episode_arrays(fresh / "base-2")
    assert a["seed"] == b["seed"]
    for x, y in zip(a["action"], b["action"], strict=True):
        np.testing.assert_array_equal(x, y)


def test_a_dead_worker_is_replaced_and_its_job_rerun(tmp_path):
    spool = make_spool()
    pool = WorkerPool(1, collect_worker, (str(spool),))
    try:
        pool.submit(("base-2", 0))
        time.sleep(0.5)
        os.kill(pool.procs[0].pid, signal.SIGKILL)
        msg = None
        t = time.monotonic()
        while msg is None and time.monotonic() - t < 120:
            msg = pool.get(timeout=0.5)
        assert msg[0] == "done" and msg[2].seed == 0 and msg[2].success and pool.restarts == 1
        assert all(Path(p).is_file() for p in msg[2].spool.values())
    finally:
        pool.close()
        import shutil

        shutil.rmtree(spool)


def test_one_collection_per_root(tmp_path):
    import fcntl

    from dynagrasp_data.collect.runner import RootBusyError

    tmp_path.mkdir(exist_ok=True)
    with open(tmp_path / ".collect.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        with pytest.raises(RootBusyError, match="another dynagrasp collect"):
            collect(CollectConfig(tasks=["base-2"], episodes=1, root=tmp_path))
    assert not (tmp_path / "base-2").exists()


def test_a_failure_inside_the_writer_never_commits_a_half_episode(tiny_base_root, tmp_path, monkeypatch):
    import shutil

    from dynagrasp_data.collect.experts import make_expert
    from dynagrasp_data.sim.env import make_env

    shutil.copytree(tiny_base_root / "base-2", tmp_path / "base-2")
    env = make_env("base-2")
    ep = run_episode(env, make_expert(env), seed=2)
    before = sidecar(tmp_path / "base-2")

    # 1) Failing while frames are fed: the buffer is dropped, the session goes on and commits.
    calls = {"n": 0}
    real_add = LeRobotDataset.add_frame

    def flaky_add(self, frame):
        calls["n"] += 1
        if calls["n"] == 10:
            raise KeyboardInterrupt
        real_add(self, frame)

    store = TaskStore.open(tmp_path, "base-2")
    monkeypatch.setattr(LeRobotDataset, "add_frame", flaky_add)
    with pytest.raises(KeyboardInterrupt):
        store.add(ep)
    store.add(ep)
    store.close()
    monkeypatch.undo()
    assert len(sidecar(tmp_path / "base-2")["episodes"]) == 3
    assert LeRobotDataset("dynagrasp/base-2", root=tmp_path / "base-2").num_episodes == 3

    # 2) Failing inside save_episode (after lerobot wrote part of it): the session is never committed.
    real_save = LeRobotDataset.save_episode

    def save_then_fail(self, *a, **kw):
        real_save(self, *a, **kw)
        raise OSError("disk full")

    store = TaskStore.open(tmp_path, "base-2")
    monkeypatch.setattr(LeRobotDataset, "save_episode", save_then_fail)
    with pytest.raises(OSError, match="disk full"):
        store.add(ep)
    store.close()  # commits nothing
    monkeypatch.undo()
    del store
    import gc

    gc.collect()  # lerobot's writer is closed: nothing of it may reappear after the rollback
    episode_files = sorted((tmp_path / "base-2/meta/episodes").rglob("*.parquet"))
    assert len(sidecar(tmp_path / "base-2")["episodes"]) == 3
    store = TaskStore.open(tmp_path, "base-2")  # rolls the broken session back
    assert len(store.episodes) == 3 and len(before["episodes"]) == 2
    assert len(sorted((tmp_path / "base-2/meta/episodes").rglob("*.parquet"))) == len(episode_files) - 1
    ds = LeRobotDataset("dynagrasp/base-2", root=tmp_path / "base-2")
    assert ds.num_episodes == 3 and len(ds) == sum(e["length"] for e in sidecar(tmp_path / "base-2")["episodes"])
    assert len(ds.meta.episodes) == 3


def test_sigterm_stops_cleanly_and_commits(tmp_path):
    ds_dir = tmp_path / "base-2"
    cmd = [sys.executable, "-m", "cli.main", "collect", "--task", "base-2", "--episodes", "20", "--root", str(tmp_path)]
    p = subprocess.Popen(
        [*cmd, "--commit-every", "1000"],
        cwd=REPO,
        env=subprocess_env(),
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    _wait_for(lambda: (info_now(ds_dir) or {}).get("total_episodes", 0) >= 1, p)
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 130, out
    assert "stopped early" in " ".join(out.split())
    n = len(sidecar(ds_dir)["episodes"])
    assert 1 <= n < 20 and not (ds_dir / JOURNAL).exists()  # what was saved got committed on the way out
    assert LeRobotDataset("dynagrasp/base-2", root=ds_dir).num_episodes == n
    assert_group_gone(p.pid)  # no worker left behind
