import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli.main import app
from dynagrasp_data.cache.job import CacheConfig, run_cache
from dynagrasp_data.datasets import dataset_refs, episode_seeds
from dynagrasp_data.policies.lerobot import FrameSource, LeRobotPolicy
from dynagrasp_data.policies.reactive import ReactivePolicy
from dynagrasp_data.sim.env import make_env
from dynagrasp_data.stores.chunks import ChunkStore, StoreMismatchError
from dynagrasp_data.testing.checkpoints import init_act_checkpoint, init_diffusion_checkpoint
from tests.helpers import check_progress, free_port

TASKS = ["base-2", "speed-1"]


def _cfg(root, out, **kw):
    return CacheConfig(vla="reactive", ckpt="fine", root=root, tasks=TASKS, out=out, rows_per_shard=64, **kw)


def test_reactive_cache_is_written_once_and_matches_a_direct_replay(tiny_root, tmp_path):
    r = run_cache(_cfg(tiny_root, tmp_path))
    assert r.status == "written" and r.rows_written == r.rows > 100
    again = run_cache(_cfg(tiny_root, tmp_path))
    assert again.status == "up-to-date" and again.rows_written == 0
    store = ChunkStore.open(r.store)
    # The chunk cached for episode 1, frame 20 of base-2 equals the policy on a fresh replay to that frame.
    ds_root = tiny_root / "base-2"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("dynagrasp/base-2", root=ds_root)
    ep_from = int(ds.meta.episodes["dataset_from_index"][1])
    actions = np.asarray(ds.hf_dataset.select(range(ep_from, ep_from + 20))["action"], np.float32)
    env = make_env("base-2", render_images=False)
    _, info = env.reset(seed=episode_seeds(ds_root)[1])
    for a in actions:
        _, _, _, _, info = env.step(a)
    direct = ReactivePolicy().chunk_from_env(env, info)[0]
    np.testing.assert_array_equal(store.read(store.row_of(0, 1, 20)), direct)


def test_changed_checkpoint_or_dataset_is_refused_unless_overwrite(tiny_root, tmp_path):
    run_cache(_cfg(tiny_root, tmp_path))
    coarse = CacheConfig(vla="reactive", ckpt="coarse", root=tiny_root, tasks=TASKS, out=tmp_path / "reactive-fine.zarr")
    with pytest.raises(StoreMismatchError, match="policy ckpt"):
        run_cache(coarse)
    fewer = CacheConfig(vla="reactive", ckpt="fine", root=tiny_root, tasks=["base-2"], out=tmp_path)
    with pytest.raises(StoreMismatchError, match="datasets"):
        run_cache(fewer)
    fewer.overwrite = True
    assert run_cache(fewer).status == "written"


def test_an_interrupted_run_resumes_at_the_first_unwritten_shard(tiny_root, tmp_path, monkeypatch):
    written = []
    real = ChunkStore.write_shard

    def flaky(self, s, chunks):
        if len(written) == 2:
            raise KeyboardInterrupt  # the job dies after two shards
        written.append(s)
        real(self, s, chunks)

    monkeypatch.setattr(ChunkStore, "write_shard", flaky)
    with pytest.raises(KeyboardInterrupt):
        run_cache(_cfg(tiny_root, tmp_path))
    monkeypatch.setattr(ChunkStore, "write_shard", real)
    store = ChunkStore.open(tmp_path / "reactive-fine.zarr")
    assert not store.complete and store.pending_shards() == list(range(2, store.num_shards))
    seen = []
    r = run_cache(_cfg(tiny_root, tmp_path), on_event=seen.append)
    assert r.status == "resumed" and r.rows_written == store.num_rows - 128
    start = check_progress(seen, "cache-chunks")  # the resumed rows count as done from the start
    assert (start["done"], start["total"]) == (128, store.num_rows) and seen[-1]["done"] == store.num_rows
    reference = run_cache(_cfg(tiny_root, tmp_path / "ref"))
    np.testing.assert_array_equal(ChunkStore.open(r.store).read(slice(None)),
                                  ChunkStore.open(reference.store).read(slice(None)))


def test_coarse_noise_is_a_function_of_the_row_not_of_the_process(tiny_root, tmp_path, monkeypatch):
    """Killed after one shard and resumed, the noisy (coarse) store equals a clean run byte for byte."""
    def coarse(out):
        return CacheConfig(vla="reactive", ckpt="coarse", root=tiny_root, tasks=TASKS, out=out, rows_per_shard=64)

    real = ChunkStore.write_shard
    calls = []

    def dies_after_one(self, s, chunks):
        if calls:
            raise KeyboardInterrupt
        calls.append(s)
        real(self, s, chunks)

    monkeypatch.setattr(ChunkStore, "write_shard", dies_after_one)
    with pytest.raises(KeyboardInterrupt):
        run_cache(coarse(tmp_path / "killed"))
    monkeypatch.setattr(ChunkStore, "write_shard", real)
    resumed = ChunkStore.open(run_cache(coarse(tmp_path / "killed")).store).read(slice(None))
    clean = ChunkStore.open(run_cache(coarse(tmp_path / "clean")).store).read(slice(None))
    fine = ChunkStore.open(run_cache(_cfg(tiny_root, tmp_path / "fine")).store).read(slice(None))
    np.testing.assert_array_equal(resumed, clean)
    assert np.abs(clean[..., :3] - fine[..., :3]).max() > 1e-4  # the noise is really there


@pytest.mark.slow
@pytest.mark.parametrize("vla,ckpt", [("reactive", "fine"), ("reactive", "coarse"), ("diffusion", "coarse")])
def test_two_ranks_split_shards_and_match_one_process(tiny_root, tmp_path, vla, ckpt):
    """2 torchrun ranks write a store equal byte for byte to one process's: also where each row's chunk is random
    (the reactive coarse noise, Diffusion's sampling noise), which is seeded per row / per batch, never per rank."""
    # a network's float sums are bitwise equal only at equal thread counts (at 2 threads Diffusion's chunks differ
    # by <= 5e-7; the noise itself is the same), and a process sizes its OpenMP pool at its start: both runs are
    # fresh processes at 1 thread, whatever this worker's count (torchrun sets 1 only where none is set)
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    tasks = TASKS
    extra = []
    if vla == "diffusion":
        extra = ["--policy-path", str(_tiny_diffusion(tiny_root / "base-2", tmp_path / "ckpt")), "--batch-size", "24"]
    args = ["-m", "cli.main", "cache-chunks", "--vla", vla, "--ckpt", ckpt, "--root", str(tiny_root), "--task",
            ",".join(tasks), "--rows-per-shard", "128", *extra]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(free_port()), *args,
           "--out", str(tmp_path / "dist")]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    dist = ChunkStore.open(tmp_path / "dist" / f"{vla}-{ckpt}.zarr")
    solo = subprocess.run([sys.executable, *args, "--out", str(tmp_path / "one")], env=env, capture_output=True,
                          text=True, timeout=600)
    assert solo.returncode == 0, solo.stdout[-2000:] + solo.stderr[-2000:]
    one = ChunkStore.open(tmp_path / "one" / f"{vla}-{ckpt}.zarr")
    assert dist.complete and dist.num_shards >= 3
    np.testing.assert_array_equal(dist.read(slice(None)), one.read(slice(None)))


@pytest.mark.slow
def test_act_cache_equals_direct_calls(tiny_root, tmp_path):
    ckpt = init_act_checkpoint(tiny_root / "base-2", tmp_path / "act", dim_model=32, dim_feedforward=64, n_heads=2,
                               n_encoder_layers=1, n_decoder_layers=1, use_vae=False)
    cfg = CacheConfig(vla="act", ckpt="coarse", root=tiny_root, tasks=["base-2"], out=tmp_path, policy_path=str(ckpt),
                      batch_size=32, rows_per_shard=64)
    r = run_cache(cfg)
    store = ChunkStore.open(r.store)
    prov = store.provenance
    assert prov["policy"]["type"] == "act" and len(prov["policy"]["hash"]) == 64
    policy = LeRobotPolicy(ckpt)
    assert not any(p.requires_grad for p in policy.policy.parameters()) and not policy.policy.training
    rows = np.array([0, 7, 80, store.num_rows - 1])
    src = FrameSource(dataset_refs(tiny_root, ["base-2"]), store.index(rows))
    direct = policy.chunk_batch(torch.utils.data.default_collate([src[i] for i in range(len(rows))]))
    np.testing.assert_allclose(store.read(rows), direct, atol=1e-5)
    assert run_cache(cfg).status == "up-to-date"


def test_cli_exit_codes(tiny_root, tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["cache-chunks", "--vla", "smolvlaa", "--root", str(tiny_root)])
    assert r.exit_code == 2 and "did you mean 'smolvla'" in r.output
    r = runner.invoke(app, ["cache-chunks", "--vla", "act", "--root", str(tiny_root), "--task", "base-2",
                            "--checkpoints", str(tmp_path)])
    assert r.exit_code == 2 and "finetune-base --vla act" in r.output
    r = runner.invoke(app, ["cache-chunks", "--vla", "reactive", "--root", str(tiny_root), "--task", "base-1"])
    assert r.exit_code == 2 and "dynagrasp collect --task base-1" in r.output
    r = runner.invoke(app, ["cache-chunks", "--vla", "reactive", "--ckpt", "fine", "--root", str(tiny_root),
                            "--task", "base-2", "--out", str(tmp_path)])
    assert r.exit_code == 0 and "written" in r.output
    assert json.loads(json.dumps(ChunkStore.open(tmp_path / "reactive-fine.zarr").provenance))["policy"]["name"] == "reactive"
    r = runner.invoke(app, ["cache-chunks", "--vla", "expert", "--root", str(tiny_root), "--task", "base-2",
                            "--out", str(tmp_path)])
    assert r.exit_code == 2 and "evaluation-only" in r.output


def _tiny_diffusion(root, out):
    """A tiny Diffusion Policy (its noise drawn from torch's global generator) in lerobot's layout, random weights."""
    return init_diffusion_checkpoint(root, out, resize_shape=(32, 32), down_dims=(16, 32), diffusion_step_embed_dim=16,
                                     spatial_softmax_num_keypoints=8, num_inference_steps=2)


@pytest.mark.slow
@pytest.mark.parametrize("vla", ["diffusion", "act"])
def test_lerobot_caches_killed_at_two_points_equal_a_clean_run(tiny_root, tmp_path, monkeypatch, vla):
    """Diffusion samples noise, ACT does not: killed after one shard, then after the next, and resumed, each store
    equals a clean single run byte for byte (batch 24 does not divide the 64-row shards: batches stop at shards)."""
    if vla == "diffusion":
        ckpt = _tiny_diffusion(tiny_root / "base-2", tmp_path / "ckpt")
    else:
        ckpt = init_act_checkpoint(tiny_root / "base-2", tmp_path / "ckpt", dim_model=32, dim_feedforward=64,
                                   n_heads=2, n_encoder_layers=1, n_decoder_layers=1, use_vae=False)

    def cfg(out):
        return CacheConfig(vla=vla, ckpt="coarse", root=tiny_root, tasks=["base-2"], out=out, policy_path=str(ckpt),
                           batch_size=24, rows_per_shard=64)

    real = ChunkStore.write_shard
    for _ in range(2):  # killed after its first shard, resumed and killed after the next one
        calls = []

        def dies(self, s, chunks, calls=calls):
            if calls:
                raise KeyboardInterrupt
            calls.append(s)
            real(self, s, chunks)

        monkeypatch.setattr(ChunkStore, "write_shard", dies)
        with pytest.raises(KeyboardInterrupt):
            run_cache(cfg(tmp_path / "killed"))
        monkeypatch.setattr(ChunkStore, "write_shard", real)
    assert ChunkStore.open(tmp_path / "killed" / f"{vla}-coarse.zarr").pending_shards()  # still something to do
    resumed = run_cache(cfg(tmp_path / "killed"))
    assert resumed.status == "resumed"
    clean = run_cache(cfg(tmp_path / "clean"))
    a, b = ChunkStore.open(resumed.store).read(slice(None)), ChunkStore.open(clean.store).read(slice(None))
    assert np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)


def test_a_second_cache_chunks_on_a_store_being_written_is_refused(tiny_root, tmp_path):
    from dynagrasp_data.cache.job import CacheConfig, run_cache
    from dynagrasp_data.files import BusyError, writer_lock

    cfg = CacheConfig(vla="reactive", ckpt="coarse", root=tiny_root, tasks=["base-2"], out=tmp_path / "c")
    with writer_lock(tmp_path / "c" / ".reactive-coarse.zarr.rank-0.lock", "held"):
        with pytest.raises(BusyError, match="another dynagrasp cache-chunks is writing to"):
            run_cache(cfg)
    assert not cfg.store_path.exists()


def test_a_frame_step_caches_every_nth_frame_with_the_chunks_of_the_dense_store(tiny_root, tmp_path):
    """``--frame-step 3``: rows at frames 0, 3, 6, ... of each episode (its first included), each the chunk the
    every-frame store holds there; it verifies, trains' sources read its rows, and a rerun with another step is
    refused."""
    from dynagrasp_data.model.data import open_sources
    from dynagrasp_data.verify import check_chunk_store

    dense = ChunkStore.open(run_cache(_cfg(tiny_root, tmp_path / "dense")).store)
    sparse = ChunkStore.open(run_cache(_cfg(tiny_root, tmp_path / "sparse", frame_step=3)).store)
    assert sparse.frame_step == 3 and dense.frame_step == 1
    index = sparse.index()
    assert (index[:, 2] % 3 == 0).all() and sparse.num_rows == sum(
        len(range(0, n, 3)) for r in dataset_refs(tiny_root, TASKS) for n in r.episode_lengths)
    rows = [dense.row_of(int(d), int(e), int(f)) for d, e, f in index]
    np.testing.assert_array_equal(sparse.read(slice(None)), dense.read(np.array(rows)))
    assert sparse.row_of(0, 1, 21) == int(np.flatnonzero((index[:, 1] == 1) & (index[:, 2] == 21))[0])
    with pytest.raises(KeyError, match="a row every 3 frames"):
        sparse.row_of(0, 1, 20)
    assert check_chunk_store(sparse.path) == []
    sources = open_sources(dataset_refs(tiny_root, TASKS), sparse.path, "reactive", "fine", 0.0)
    assert (sources.train[:, 3] % 3 == 0).all() and len(sources.train) == sparse.num_rows
    with pytest.raises(StoreMismatchError, match="frame step: store has 3, expected 1"):
        run_cache(_cfg(tiny_root, tmp_path / "sparse"))
    with pytest.raises(ValueError, match="--frame-step must be >= 1"):
        _cfg(tiny_root, tmp_path, frame_step=0)
