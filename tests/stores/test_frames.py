import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli.main import app
from dynagrasp_data.datasets import dataset_refs
from dynagrasp_data.features import CAMERAS, OBS_IMAGES
from dynagrasp_data.model.config import VideoEncoderConfig
from dynagrasp_data.model.video import VideoEncoder
from dynagrasp_data.stores.chunks import StoreMismatchError
from dynagrasp_data.stores.frames import FramesConfig, FrameStore, resize_frames, run_cache_frames
from tests.helpers import check_progress

TASKS = ["base-2", "speed-1"]


def _cfg(root, out, size=32, **kw):
    return FramesConfig(size=size, root=root, tasks=TASKS, out=out, **kw)


def test_cached_frames_are_lerobots_frames_resized_as_the_encoder_resizes(tiny_root, tmp_path):
    r = run_cache_frames(_cfg(tiny_root, tmp_path))
    assert r.status == "written" and r.frames_written == r.frames > 100
    store = FrameStore.open(r.store)
    assert store.complete and store.size == 32
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("dynagrasp/base-2", root=tiny_root / "base-2", return_uint8=True)
    enc = VideoEncoder(VideoEncoderConfig(hidden_size=12, num_layers=1, num_heads=2, patch_size=8, crop_size=32,
                                          tubelet_size=1, num_frames=1), width=8)
    for i in (0, 17, len(ds) - 1):  # first episode, inside it, last frame of the last episode
        item = ds[i]
        full = torch.stack([item[OBS_IMAGES[c]] for c in CAMERAS])  # (K, 3, 256, 256) uint8
        cached = torch.from_numpy(store.read("base-2", slice(i, i + 1))[0])  # (K, 3, 32, 32)
        np.testing.assert_array_equal(cached.numpy(), resize_frames(full, 32))
        # what the encoder sees from the cache equals what it sees from the video within the rounding to uint8
        a = enc.preprocess(full[:, None][None])  # (K, 1, 3, 32, 32)
        b = enc.preprocess(cached[:, None][None])
        assert torch.equal(a, b)  # bit for bit: the cache holds what the encoder makes of the decoded frame
    assert run_cache_frames(_cfg(tiny_root, tmp_path)).status == "up-to-date"


def test_killed_run_resumes_to_the_same_store_and_mismatch_is_refused(tiny_root, tmp_path, monkeypatch):
    real = FrameStore.write_episode
    calls = []

    def dies(self, *a, **kw):
        if len(calls) == 1:
            raise KeyboardInterrupt
        calls.append(a)
        real(self, *a, **kw)

    monkeypatch.setattr(FrameStore, "write_episode", dies)
    with pytest.raises(KeyboardInterrupt):
        run_cache_frames(_cfg(tiny_root, tmp_path / "k"))
    monkeypatch.setattr(FrameStore, "write_episode", real)
    partial = FrameStore.open(tmp_path / "k" / "frames-32px.zarr")
    assert not partial.complete and partial.pending("base-2") == [1]
    seen = []
    r = run_cache_frames(_cfg(tiny_root, tmp_path / "k"), on_event=seen.append)
    assert r.status == "resumed" and r.frames_written == r.frames - len(calls[0][3])
    start = check_progress(seen, "cache-frames")
    assert (start["done"], start["total"]) == (len(calls[0][3]), r.frames) and seen[-1]["done"] == r.frames
    seen.clear()
    clean = run_cache_frames(_cfg(tiny_root, tmp_path / "c", workers=2), on_event=seen.append)
    assert check_progress(seen, "cache-frames")["done"] == 0 and seen[-1]["done"] == clean.frames
    for name in TASKS:
        np.testing.assert_array_equal(FrameStore.open(r.store).read(name, slice(None)),
                                      FrameStore.open(clean.store).read(name, slice(None)))
    with pytest.raises(StoreMismatchError, match="datasets"):
        run_cache_frames(FramesConfig(size=32, root=tiny_root, tasks=["base-2"], out=r.store))
    with pytest.raises(StoreMismatchError, match="size") as e:
        FrameStore.open(r.store).check(dataset_refs(tiny_root, TASKS), size=64)
    assert (f"`dynagrasp cache-frames --size 64 --root {tiny_root} --task {','.join(TASKS)} --out {r.store} --overwrite`"
            in str(e.value))


def test_cli(tiny_root, tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["cache-frames", "--size", "16", "--root", str(tiny_root), "--task", "base-2",
                            "--out", str(tmp_path)])
    assert r.exit_code == 0 and "written" in r.output, r.output
    r = runner.invoke(app, ["cache-frames", "--size", "16", "--root", str(tiny_root), "--task", "base-2",
                            "--out", str(tmp_path)])
    assert r.exit_code == 0 and "up to date" in r.output
    r = runner.invoke(app, ["cache-frames", "--size", "3", "--root", str(tiny_root), "--task", "base-2"])
    assert r.exit_code == 2 and "--size" in r.output
    r = runner.invoke(app, ["cache-frames", "--size", "16", "--root", str(tiny_root), "--task", "base-1"])
    assert r.exit_code == 2 and "dynagrasp collect --task base-1" in r.output


def test_raw_reader_equals_zarr_and_the_zstd_layout_and_names_damage(tiny_root, tmp_path):
    from dynagrasp_data.stores.chunks import StoreSchemaError
    from dynagrasp_data.stores.frames import _RawFrames

    raw = run_cache_frames(_cfg(tiny_root, tmp_path / "raw", size=16))
    zst = run_cache_frames(_cfg(tiny_root, tmp_path / "zstd", size=16, compression="zstd"))
    a, b = FrameStore.open(raw.store), FrameStore.open(zst.store)
    assert (a.compression, b.compression) == ("none", "zstd")
    assert raw.bytes > 2 * zst.bytes  # the raw layout trades disk for reading speed
    rng = np.random.default_rng(0)
    for name in TASKS:
        n = a.group[name]["frames"].shape[0]
        assert _RawFrames.applies(a.group[name]["frames"]) and not _RawFrames.applies(b.group[name]["frames"])
        idx = np.unique(rng.integers(0, n, 40))
        idx = np.concatenate([[0], idx, [n - 1]])  # first and last frame (the last chunk is a partial one)
        fast = a.read(name, idx)
        assert name in a._raw  # the direct reader served it
        np.testing.assert_array_equal(fast, b.read(name, idx))
        np.testing.assert_array_equal(fast, a.group[name]["frames"].get_orthogonal_selection((idx,) + (slice(None),) * 4))
        np.testing.assert_array_equal(a.read(name, slice(3, 9)), b.read(name, slice(3, 9)))
    with pytest.raises(StoreMismatchError, match="compression"):
        run_cache_frames(_cfg(tiny_root, tmp_path / "raw", size=16, compression="zstd"))
    # a truncated chunk file is named, not read as zeros
    chunk = next((raw.store / "speed-1" / "frames" / "c").rglob("0"))
    while chunk.is_dir():
        chunk = next(chunk.iterdir())
    chunk.write_bytes(chunk.read_bytes()[:100])
    with pytest.raises(StoreSchemaError, match="damaged"):
        FrameStore.open(raw.store).read("speed-1", np.array([0, 1]))


def test_a_flipped_byte_in_a_frame_is_named_in_both_layouts_never_read_as_pixels(tiny_root, tmp_path):
    """Raw chunks keep their length when bytes are flipped: every frame read is checked against its CRC-32 (single
    reads and the training loader's windows alike); the zstd layout's chunks fail their zstd checksum."""
    from dynagrasp_data.stores.chunks import StoreSchemaError
    from dynagrasp_data.stores.frames import frame_crcs

    raw = run_cache_frames(_cfg(tiny_root, tmp_path / "raw", size=16))
    zst = run_cache_frames(_cfg(tiny_root, tmp_path / "zstd", size=16, compression="zstd"))
    a = FrameStore.open(raw.store)
    good = a.read("speed-1", np.array([0, 1, 2]))
    np.testing.assert_array_equal(a.group["speed-1"]["crc"][:3], frame_crcs(good))
    for store, layout in ((raw.store, "raw"), (zst.store, "zstd")):
        chunk = next(f for f in sorted((store / "speed-1" / "frames" / "c").rglob("*")) if f.is_file())
        data = bytearray(chunk.read_bytes())
        at = min(len(data) - 8, 1000) if layout == "raw" else len(data) // 2
        for k in range(at, at + 8):
            data[k] ^= 0x5A
        chunk.write_bytes(bytes(data))
        s = FrameStore.open(store)
        with pytest.raises((StoreSchemaError, RuntimeError), match="CRC-32|damaged|corrupt|checksum"):
            s.read("speed-1", np.arange(0, 4) if layout == "raw" else slice(0, s.group["speed-1"]["frames"].shape[0]))
    out = np.zeros((1, 3, 2, 3, 16, 16), np.uint8)
    with pytest.raises(StoreSchemaError, match="frame 0 fails its CRC-32"):
        FrameStore.open(raw.store).read_windows("speed-1", np.array([[0, 1]]), out, np.array([0]))


def test_a_second_cache_frames_on_a_store_being_written_is_refused(tiny_root, tmp_path):
    from dynagrasp_data.files import writer_lock

    store = tmp_path / "frames-16px.zarr"
    with writer_lock(tmp_path / ".frames-16px.zarr.lock", "held"):
        r = CliRunner().invoke(app, ["cache-frames", "--size", "16", "--root", str(tiny_root), "--task", "base-2",
                                     "--out", str(tmp_path)])
    assert r.exit_code == 2 and "another dynagrasp cache-frames is writing to" in r.output, r.output
    assert not store.exists()
