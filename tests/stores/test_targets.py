import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from dynagrasp_data.datasets import dataset_refs, episode_seeds
from dynagrasp_data.stores import targets as targets_mod
from dynagrasp_data.stores.chunks import StoreMismatchError
from dynagrasp_data.stores.targets import MAX_GOALS, ReplayMismatchError, TargetsConfig, TargetStore, run_cache_targets

TASKS = ["base-2", "speed-1"]


def test_labels_are_the_simulated_target_at_each_observation(tiny_root, tmp_path, env_cache):
    r = run_cache_targets(TargetsConfig(root=tiny_root, tasks=TASKS, out=tmp_path))
    assert r.status == "written" and r.frames_written == r.frames > 100 and r.max_replay_err == 0.0
    store = TargetStore.open(r.store)
    store.check(dataset_refs(tiny_root, TASKS))
    for name in TASKS:
        lab, placed, baskets = store.read(name), store.placed(name), store.baskets(name)
        ref = dataset_refs(tiny_root, [name])[0]
        assert store.goals(name) == 1 and lab.shape == (ref.frames, MAX_GOALS, 4)
        assert np.isfinite(lab[:, 0]).all() and np.isnan(lab[:, 1:]).all()  # one goal: the other slots are empty
        env = env_cache(name, render_images=False)
        _, info = env.reset(seed=episode_seeds(tiny_root / name)[0])
        o = info["objects"][env.spec_task.targets[0]]
        np.testing.assert_allclose(lab[0, 0], [o["pos"][0], o["pos"][1], o["linvel"][0], o["linvel"][1]], atol=1e-6)
        if env.spec_task.success.kind == "lift":  # no basket, never placed
            assert not placed.any() and (baskets[:, 0] == 0).all()
        else:  # the goal's basket where the reset put it
            goal = env.spec_task.success.goals[0]
            np.testing.assert_allclose(baskets[0, 0], info["baskets"][goal.basket]["pos"][:2], atol=1e-6)
            assert not placed[0, 0]
        lab = lab[:, 0]
        # the first frames (the ball rolls free): the velocity labels are the positions' rate of change at 30 Hz
        speed = float(np.linalg.norm(lab[:10, 2:], axis=1).mean())
        rate = np.diff(lab[:11, :2], axis=0) * 30  # (10, 2) m/s
        assert speed > 0.03 and np.abs(rate - lab[:10, 2:]).max() < 0.15 * speed
    assert run_cache_targets(TargetsConfig(root=tiny_root, tasks=TASKS, out=tmp_path)).status == "up-to-date"
    with pytest.raises(StoreMismatchError, match="datasets"):
        run_cache_targets(TargetsConfig(root=tiny_root, tasks=["base-2"], out=tmp_path))
    with pytest.raises(StoreMismatchError, match="cache-targets"):
        store.check([*dataset_refs(tiny_root, ["base-2"]), _changed(dataset_refs(tiny_root, ["speed-1"])[0])])


def _changed(ref):  # the same dataset after a re-collection
    from dataclasses import replace

    return replace(ref, fingerprint="0" * 64)


def test_a_replay_that_leaves_the_recording_is_refused_naming_the_episode(tiny_root, tmp_path, monkeypatch):
    import dynagrasp_data.datasets as ds

    real = ds.episode_seeds
    monkeypatch.setattr(ds, "episode_seeds", lambda root: [s + 1 for s in real(root)])  # the wrong seeds
    with pytest.raises(ReplayMismatchError, match=r"speed-1 episode 0 \(seed 1\)"):
        run_cache_targets(TargetsConfig(root=tiny_root, tasks=["speed-1"], out=tmp_path))


def test_killed_run_resumes_to_the_same_labels(tiny_root, tmp_path, monkeypatch):
    real, calls = targets_mod.replay_dataset, []

    def dies(ref, *a, **kw):
        if calls:
            raise KeyboardInterrupt
        calls.append(ref.name)
        return real(ref, *a, **kw)

    monkeypatch.setattr(targets_mod, "replay_dataset", dies)
    with pytest.raises(KeyboardInterrupt):
        run_cache_targets(TargetsConfig(root=tiny_root, tasks=TASKS, out=tmp_path / "k"))
    monkeypatch.setattr(targets_mod, "replay_dataset", real)
    partial = TargetStore.open(tmp_path / "k" / "target-state.zarr")
    assert not partial.complete and [partial.done(n) for n in TASKS] == [True, False]
    r = run_cache_targets(TargetsConfig(root=tiny_root, tasks=TASKS, out=tmp_path / "k"))
    assert r.status == "resumed" and r.frames_written == dataset_refs(tiny_root, ["speed-1"])[0].frames
    clean = run_cache_targets(TargetsConfig(root=tiny_root, tasks=TASKS, out=tmp_path / "c", workers=2))
    for name in TASKS:
        a, b = TargetStore.open(r.store), TargetStore.open(clean.store)
        np.testing.assert_array_equal(a.read(name), b.read(name))
        np.testing.assert_array_equal(a.placed(name), b.placed(name))
        np.testing.assert_array_equal(a.baskets(name), b.baskets(name))


def test_cli(tiny_root, tmp_path):
    runner = CliRunner()
    args = ["cache-targets", "--root", str(tiny_root), "--task", "base-2", "--out", str(tmp_path)]
    r = runner.invoke(app, args)
    assert r.exit_code == 0 and "written" in r.output and "replays match" in r.output, r.output
    r = runner.invoke(app, args)
    assert r.exit_code == 0 and "up to date" in r.output
    r = runner.invoke(app, ["cache-targets", "--root", str(tiny_root), "--task", "base-1"])
    assert r.exit_code == 2 and "dynagrasp collect --task base-1" in r.output
    r = runner.invoke(app, ["cache-targets", "--root", str(tiny_root), "--task", "base-2", "--workers", "0"])
    assert r.exit_code == 2 and "--workers" in r.output


def test_a_multi_goal_task_is_labelled_goal_by_goal_in_instructed_order(amount_root, tmp_path, env_cache):
    r = run_cache_targets(TargetsConfig(root=amount_root, tasks=["amount-2"], out=tmp_path))
    store = TargetStore.open(r.store)
    lab, placed, baskets = store.read("amount-2"), store.placed("amount-2"), store.baskets("amount-2")
    env = env_cache("amount-2", render_images=False)
    goals = env.spec_task.success.goals
    assert store.goals("amount-2") == len(goals) == 2 and np.isnan(lab[:, 2]).all() and not placed[:, 2].any()
    _, info = env.reset(seed=episode_seeds(amount_root / "amount-2")[0])
    for k, goal in enumerate(goals):  # slot k: goal k's object and basket (the cube, then the ball)
        o = info["objects"][goal.obj]
        np.testing.assert_allclose(lab[0, k, :2], o["pos"][:2], atol=1e-6)
        np.testing.assert_allclose(baskets[0, k], info["baskets"][goal.basket]["pos"][:2], atol=1e-6)
    # recorded by the expert in order: the cube is placed part-way and stays placed; the ball's placement is the
    # success that ends the recording, after its last observation
    first = int(np.argmax(placed[:, 0]))
    assert 0 < first < len(placed) - 30 and placed[first:, 0].all() and not placed[:, 1].any()


@pytest.mark.parametrize("damage", ["deleted", "flipped"])
def test_a_damaged_label_file_is_relabelled_by_the_same_command(tiny_root, tmp_path, damage):
    """A label array's file deleted or with flipped bytes: ``cache-targets`` says it repaired the dataset and its
    labels equal a clean run's; the dataset beside it is not replayed again."""
    r = run_cache_targets(TargetsConfig(root=tiny_root, tasks=TASKS, out=tmp_path / "t"))
    store = TargetStore.open(r.store)
    arr = store.group["speed-1"]["target"]
    f = r.store / "speed-1" / "target" / arr.metadata.encode_chunk_key((0, 0, 0))
    if damage == "deleted":
        f.unlink()
    else:
        data = bytearray(f.read_bytes())
        data[len(data) // 2: len(data) // 2 + 8] = bytes(b ^ 0xFF for b in data[len(data) // 2: len(data) // 2 + 8])
        f.write_bytes(bytes(data))
    assert TargetStore.open(r.store).damaged("speed-1") and TargetStore.open(r.store).damaged("base-2") is None
    again = run_cache_targets(TargetsConfig(root=tiny_root, tasks=TASKS, out=tmp_path / "t"))
    assert again.status == "repaired" and again.frames_written == dataset_refs(tiny_root, ["speed-1"])[0].frames
    np.testing.assert_array_equal(TargetStore.open(r.store).read("speed-1"), TargetStore.open(
        run_cache_targets(TargetsConfig(root=tiny_root, tasks=TASKS, out=tmp_path / "clean")).store).read("speed-1"))
    assert run_cache_targets(TargetsConfig(root=tiny_root, tasks=TASKS, out=tmp_path / "t")).status == "up-to-date"


def test_a_second_cache_targets_on_a_store_being_written_is_refused(tiny_root, tmp_path):
    from dynagrasp_data.files import writer_lock

    with writer_lock(tmp_path / ".target-state.zarr.lock", "held"):
        r = CliRunner().invoke(app, ["cache-targets", "--root", str(tiny_root), "--task", "base-2",
                                     "--out", str(tmp_path)])
    assert r.exit_code == 2 and "another dynagrasp cache-targets is writing to" in r.output, r.output
    assert not (tmp_path / "target-state.zarr").exists()
