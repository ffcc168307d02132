"""Integrity checks (``dynagrasp_data/verify.py``): each kind of damage is found by ``verify`` and refused (or
repaired) by the command that would use the damaged input."""

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from dynagrasp_data.cache.job import CacheConfig, run_cache
from dynagrasp_data.datasets import dataset_refs
from dynagrasp_data.stores.chunks import ChunkStore
from dynagrasp_data.verify import DamagedError, check_chunk_store, check_dataset, check_frame_store, check_path

TASKS = ["base-2", "speed-1"]


@pytest.fixture
def copy(tiny_root, tmp_path):
    """A private copy of the collection root (``tests/conftest.py``), free to damage."""
    shutil.copytree(tiny_root, tmp_path / "ds")
    return tmp_path / "ds"


def _store(ds, out, **kw):
    return run_cache(CacheConfig(vla="reactive", ckpt="fine", root=ds, tasks=TASKS, out=out, rows_per_shard=64, **kw))


def _shard_file(path, s):
    arr = ChunkStore.open(path).group["chunks"]
    return path / "chunks" / arr.metadata.encode_chunk_key((s, 0, 0))


def test_undamaged_inputs_verify_clean(copy, tmp_path):
    from dynagrasp_data.stores.frames import FramesConfig, run_cache_frames

    store = _store(copy, tmp_path / "c").store
    frames = run_cache_frames(FramesConfig(size=16, root=copy, tasks=TASKS, out=tmp_path / "f")).store
    assert check_path(copy) == ("collection", [])
    assert check_path(copy / "base-2", full=True) == ("dataset", [])
    assert check_path(store) == ("chunk-store", [])
    assert check_path(frames, full=True) == ("frame-store", [])
    r = CliRunner().invoke(app, ["verify", str(copy), str(store), str(frames)])
    assert r.exit_code == 0 and r.output.count("intact") == 3, r.output


@pytest.mark.parametrize("damage", ["deleted", "truncated"])
def test_a_damaged_shard_is_found_and_cache_chunks_rewrites_it_exactly(copy, tmp_path, damage):
    path = _store(copy, tmp_path / "c").store
    clean = ChunkStore.open(path).read(slice(None))
    f = _shard_file(path, 1)
    if damage == "deleted":
        f.unlink()
    else:
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    problems = check_chunk_store(path)
    assert [p.shard for p in problems] == [1] and str(f) in problems[0].path
    assert "cache-chunks --vla reactive --ckpt fine" in problems[0].fix
    r = _store(copy, tmp_path / "c")  # "up to date" only for an intact store: the shard is rewritten
    assert r.status == "repaired" and r.rows_written == 64
    np.testing.assert_array_equal(ChunkStore.open(path).read(slice(None)), clean)
    assert check_chunk_store(path) == [] and _store(copy, tmp_path / "c").status == "up-to-date"


def test_a_damaged_index_is_refused_by_cache_chunks_and_train(copy, tmp_path):
    from dynagrasp_data.model.data import open_sources

    path = _store(copy, tmp_path / "c").store
    idx = path / "index" / "c" / "0" / "0"
    idx.write_bytes(idx.read_bytes()[:10])
    problems = check_chunk_store(path)
    assert problems and "index" in problems[0].what and problems[0].shard is None
    with pytest.raises(DamagedError, match="row index damaged"):
        _store(copy, tmp_path / "c")
    with pytest.raises(DamagedError, match="index"):
        open_sources(dataset_refs(copy, TASKS), path, "reactive", "fine", 0.5)
    r = CliRunner().invoke(app, ["verify", str(path)])
    assert r.exit_code == 1 and "index" in r.output and "Traceback" not in r.output


def _data_file(ds):
    return sorted((ds / "data").rglob("*.parquet"))[0]


def _video(ds):
    return sorted((ds / "videos").rglob("*.mp4"))[0]


@pytest.mark.parametrize("damage", ["truncated parquet", "deleted mp4", "truncated mp4", "edited fps"])
def test_damaged_datasets_are_found_and_refused(copy, tmp_path, damage):
    from dynagrasp_data.collect.recorder import DatasetError, TaskStore

    ds = copy / "base-2"
    if damage == "truncated parquet":
        f = _data_file(ds)
        f.write_bytes(f.read_bytes()[:200])
    elif damage == "deleted mp4":
        f = _video(ds)
        f.unlink()
    elif damage == "truncated mp4":
        f = _video(ds)
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    else:
        f = ds / "meta" / "info.json"
        info = json.loads(f.read_text())
        f.write_text(json.dumps({**info, "fps": 15}))
    problems = check_dataset(ds)
    assert problems and problems[0].path == str(f), problems
    assert "dynagrasp collect --task base-2" in problems[0].fix or "fps" in problems[0].what
    before = sorted((p.relative_to(ds), p.stat().st_size) for p in ds.rglob("*") if p.is_file())
    with pytest.raises(DatasetError, match="damaged|fps"):  # collect refuses to append to it
        TaskStore.open(copy, "base-2")
    with pytest.raises(DamagedError, match="damaged"):  # the cheap check every job runs (no video decoded)
        dataset_refs(copy, TASKS)
    r = CliRunner().invoke(app, ["verify", str(copy)])
    assert r.exit_code == 1 and f.name in r.output and "Traceback" not in r.output, r.output
    after = sorted((p.relative_to(ds), p.stat().st_size) for p in ds.rglob("*") if p.is_file())
    assert before == after  # nothing was touched


@pytest.mark.parametrize("compression, damage", [("none", "deleted"), ("none", "truncated"), ("zstd", "deleted")])
def test_a_damaged_frame_cache_is_found_and_the_printed_repair_rewrites_it_exactly(copy, tmp_path, compression, damage):
    """``verify`` names the file and a command; that command, run as printed, rewrites the episodes the file held
    (the store equals a clean one, byte for byte in its frames) and says it repaired it."""
    import shlex

    from dynagrasp_data.stores.frames import FramesConfig, FrameStore, run_cache_frames

    cfg = dict(size=16, root=copy, tasks=TASKS, compression=compression)
    frames = run_cache_frames(FramesConfig(out=tmp_path / "f", **cfg)).store
    clean = run_cache_frames(FramesConfig(out=tmp_path / "clean", **cfg)).store
    f = next(p for p in (frames / "speed-1" / "frames").rglob("*") if p.is_file() and p.name != "zarr.json")
    if damage == "deleted":
        f.unlink()
    else:
        f.write_bytes(f.read_bytes()[:50])
    problems = check_frame_store(frames)
    assert len(problems) == 1 and problems[0].path == str(f), problems
    fix = problems[0].fix
    assert f"--size 16 --compression {compression} --root {copy} --task base-2,speed-1" in fix and "--overwrite" not in fix
    args = shlex.split(fix[fix.index("`") + 1: fix.rindex("`")])
    assert args[0] == "dynagrasp"
    r = CliRunner().invoke(app, args[1:])
    assert r.exit_code == 0 and "repaired" in r.output, r.output
    assert check_frame_store(frames) == []
    a, b = FrameStore.open(frames), FrameStore.open(clean)
    for name in TASKS:
        np.testing.assert_array_equal(a.read(name, slice(None)), b.read(name, slice(None)))
    r = CliRunner().invoke(app, args[1:])
    assert r.exit_code == 0 and "up to date" in r.output


def test_verify_bad_paths_exit_2(tmp_path):
    r = CliRunner().invoke(app, ["verify", str(tmp_path / "nope")])
    assert r.exit_code == 2 and "does not exist" in " ".join(r.output.split())
    r = CliRunner().invoke(app, ["verify", str(tmp_path)])
    assert r.exit_code == 2 and "not a dataset" in " ".join(r.output.split())


@pytest.mark.parametrize("target", ["parquet", "mp4"])
def test_a_same_length_change_to_a_dataset_file_is_found_by_verify_full(copy, target):
    """The sidecar's content manifest (size + sha256 per file, written at every commit): 8 bytes flipped in a
    parquet or mp4 keep the file's length and pass the cheap checks; ``verify --full`` names the file."""
    ds = copy / "base-2"
    assert check_dataset(ds, decode=True) == []
    f = _data_file(ds) if target == "parquet" else _video(ds)
    raw = bytearray(f.read_bytes())
    at = len(raw) // 2
    for k in range(at, at + 8):
        raw[k] ^= 0xFF
    f.write_bytes(bytes(raw))
    problems = check_dataset(ds, decode=True)
    assert any(p.path == str(f) and "sha256" in p.what for p in problems), problems
    r = CliRunner().invoke(app, ["verify", str(ds), "--full"])
    assert r.exit_code == 1 and f.name in r.output and "Traceback" not in r.output, r.output


def test_verify_and_train_agree_that_an_unfinished_chunk_store_is_not_intact(copy, tmp_path):
    from dynagrasp_data.stores.chunks import ChunkStore
    from dynagrasp_data.verify import check_path

    path = _store(copy, tmp_path / "c").store
    s = ChunkStore.open(path, mode="r+")
    s.group["shard_done"][0] = False
    s.group.attrs["complete"] = False
    kind, problems = check_path(path)
    assert kind == "chunk-store" and [p.what.split(":")[0] for p in problems] == ["incomplete"]
    assert "dynagrasp cache-chunks --vla reactive --ckpt fine" in problems[0].fix and "writes the rest" in problems[0].fix
    assert check_chunk_store(path) == []  # what cache-chunks reads before it resumes: no damage, just work left
