"""A new base policy is one class plus its registry entry: this file defines one and runs ``cache-chunks`` and
``eval`` (with spawned workers) with it, with no other edit anywhere."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from dynagrasp_data.features import HORIZON
from dynagrasp_data.policies import POLICIES, PolicySpec
from dynagrasp_data.stores.chunks import ChunkStore

LIFT = 0.001  # m per step: the toy's chunks rise 1 mm a step, gripper open


class RisingPolicy:
    """A toy base policy: every chunk moves the hand straight up, the same at every frame."""

    type = "rising"
    needs_images = False

    def __init__(self, ref, device: str = "cpu"):
        self.hash = ref.hash

    @staticmethod
    def _chunks(n: int) -> np.ndarray:
        out = np.zeros((n, HORIZON, 7), np.float32)
        out[:, :, 2] = LIFT
        return out

    def reset(self, env, seed: int) -> None:
        pass

    def chunk(self, env, obs: dict, info: dict) -> np.ndarray:
        return self._chunks(1)

    def advance(self, n: int) -> None:
        pass

    def cache_shards(self, refs, store, shards, *, batch_size, num_workers, on_rows):
        for s in shards:
            lo, hi = store.shard_rows(s)
            on_rows(hi - lo)
            yield s, self._chunks(hi - lo)


@pytest.fixture
def rising():
    POLICIES.add("rising", PolicySpec("rising", "a toy that lifts the hand", RisingPolicy, hash_format="rising-{ckpt}"))
    yield
    POLICIES.remove("rising")


def test_a_toy_policy_caches_and_evaluates_with_no_other_edit(rising, tiny_root, tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["cache-chunks", "--vla", "rising", "--root", str(tiny_root), "--task", "base-2",
                            "--out", str(tmp_path / "caches")])
    assert r.exit_code == 0, r.output
    store = ChunkStore.open(tmp_path / "caches" / "rising-coarse.zarr")
    assert store.provenance["policy"] == {"name": "rising", "ckpt": "coarse", "type": "rising", "hash": "rising-coarse",
                                          "path": None}
    np.testing.assert_array_equal(store.read(slice(0, store.num_rows)), RisingPolicy._chunks(store.num_rows))
    out = tmp_path / "results"
    r = runner.invoke(app, ["eval", "--vla", "rising", "--task", "base-2", "--episodes", "2", "--max-steps", "12",
                            "--workers", "2", "--out", str(out)])
    assert r.exit_code == 0, r.output
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [(e["vla"], e["policy_hash"], e["steps"]) for e in records] == [("rising", "rising-coarse", 12)] * 2
