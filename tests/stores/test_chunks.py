import numpy as np
import pytest
import zarr

from dynagrasp_data.stores.chunks import (
    HORIZON,
    ChunkStore,
    DatasetRef,
    StoreSchemaError,
    provenance_diff,
)

REFS = [DatasetRef("base-1", "/r/base-1", "f1", (70, 90)), DatasetRef("base-2", "/r/base-2", "f2", (200,))]
PROV = {"policy": {"name": "act", "ckpt": "coarse", "type": "act", "hash": "h0"}}


def _filled(tmp_path, rows_per_shard=128):
    s = ChunkStore.create(tmp_path / "s.zarr", REFS, PROV, rows_per_shard=rows_per_shard)
    data = np.random.default_rng(0).normal(size=(s.num_rows, HORIZON, 7)).astype(np.float32)
    for k in s.pending_shards():
        lo, hi = s.shard_rows(k)
        s.write_shard(k, data[lo:hi])
    s.finalize()
    return s, data


def test_round_trip_index_and_episodes(tmp_path):
    s, data = _filled(tmp_path)
    s = ChunkStore.open(s.path)
    assert s.complete and s.num_rows == 360 and s.num_shards == 3
    np.testing.assert_array_equal(s.read(slice(None)), data)
    rows = np.array([0, 69, 70, 159, 160, 359])
    np.testing.assert_array_equal(s.read(rows), data[rows])
    np.testing.assert_array_equal(s.index(rows), [[0, 0, 0], [0, 0, 69], [0, 1, 0], [0, 1, 89], [1, 0, 0], [1, 0, 199]])
    assert s.row_of(1, 0, 5) == 165
    np.testing.assert_array_equal(s.episodes(), [[0, 0, 0, 70], [0, 1, 70, 160], [1, 0, 160, 360]])
    prov = s.provenance
    assert prov["policy"]["hash"] == "h0" and prov["datasets"][1]["frames"] == 200 and prov["horizon"] == HORIZON


def test_shards_are_the_write_unit_and_track_progress(tmp_path):
    s = ChunkStore.create(tmp_path / "s.zarr", REFS, PROV, rows_per_shard=128)
    assert s.pending_shards() == [0, 1, 2]
    s.write_shard(1, np.zeros((128, HORIZON, 7)))
    assert s.pending_shards() == [0, 2]
    with pytest.raises(RuntimeError, match="not written"):
        s.finalize()
    with pytest.raises(ValueError, match="shape"):
        s.write_shard(2, np.zeros((10, HORIZON, 7)))  # last shard has 360 - 256 = 104 rows
    bad = np.zeros((104, HORIZON, 7))
    bad[3, 2, 1] = np.nan
    with pytest.raises(FloatingPointError, match="NaN"):
        s.write_shard(2, bad)
    assert s.pending_shards() == [0, 2]  # nothing was marked
    with pytest.raises(ValueError, match="multiple"):
        ChunkStore.create(tmp_path / "t.zarr", REFS, PROV, rows_per_shard=100)


def test_schema_is_checked_on_open(tmp_path):
    s, _ = _filled(tmp_path)
    g = zarr.open_group(str(s.path), mode="r+")
    g.attrs["horizon"] = 20
    with pytest.raises(StoreSchemaError, match="H=20"):
        ChunkStore.open(s.path)
    g.attrs["horizon"] = HORIZON
    g.attrs["schema_version"] = 99
    with pytest.raises(StoreSchemaError, match="schema_version"):
        ChunkStore.open(s.path)
    with pytest.raises(FileNotFoundError, match="cache-chunks"):
        ChunkStore.open(tmp_path / "missing.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(StoreSchemaError):
        ChunkStore.open(tmp_path / "plain")
    with pytest.raises(FileExistsError):
        ChunkStore.create(s.path, REFS, PROV)


def test_provenance_diff_names_what_changed():
    have = {**PROV, "datasets": [r.to_json() for r in REFS], "horizon": HORIZON}
    assert provenance_diff(have, have) == []
    other = {**have, "policy": {**PROV["policy"], "hash": "h1"}}
    assert any("hash" in d for d in provenance_diff(have, other))
    refs2 = [REFS[0], DatasetRef("base-2", "/r/base-2", "f3", (200,))]
    assert any("fingerprint" in d for d in provenance_diff(have, {**have, "datasets": [r.to_json() for r in refs2]}))


def test_same_length_corruption_is_an_error_naming_the_store_never_numbers(tmp_path):
    """Every chunk carries its zstd checksum: 8 bytes flipped anywhere in a shard (the file keeps its length) make
    reading it an error that names the store and the repair, and ``verify`` names the shard; nothing is read as
    values. (Without the checksum nearly every such flip decodes to other numbers.)"""
    from dynagrasp_data.verify import check_chunk_store

    s, want = _filled(tmp_path)
    shard = s.path / "chunks" / s.group["chunks"].metadata.encode_chunk_key((0, 0, 0))
    orig = shard.read_bytes()
    for off in range(0, len(orig) - 64, 211):  # payloads, chunk headers and the shard index alike
        raw = bytearray(orig)
        for k in range(off, off + 8):
            raw[k] ^= 0xFF
        shard.write_bytes(bytes(raw))
        with pytest.raises(StoreSchemaError, match=r"rows 0\.\.127 is damaged.*dynagrasp verify"):
            ChunkStore.open(s.path).read(slice(0, 128))
    [problem] = check_chunk_store(s.path)
    assert problem.shard == 0 and "unreadable" in problem.what and "cache-chunks" in problem.fix
    np.testing.assert_array_equal(ChunkStore.open(s.path).read(slice(128, 256)), want[128:256])  # the other shard
