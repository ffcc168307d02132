"""The motion probe: ridge R^2 on known relations, and features / targets gathered by replay from a frame cache."""

import numpy as np
import pytest

from dynagrasp_data.model.probe import FEATURES, TARGETS, ProbeData, collect, ridge_r2, run_probe
from tests.helpers import save_tiny_dynawm
from tests.model.test_data import TASK, build_tiny


def test_ridge_r2_scores_a_linear_relation_near_one_and_noise_near_zero():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 5))
    y = np.stack([x @ rng.normal(size=5), rng.normal(size=400)], axis=1)
    train = np.arange(400) < 300
    r2 = ridge_r2(x, y, train, alpha=1e-3)
    assert r2[0] > 0.99 and abs(r2[1]) < 0.1


def test_probe_splits_by_episode_and_reports_every_feature_set():
    rng = np.random.default_rng(1)
    n = 300
    target = rng.normal(size=(n, 4))
    data = ProbeData(video=np.concatenate([target, rng.normal(size=(n, 8))], 1), state=rng.normal(size=(n, 9)),
                     target=target, episode=np.repeat(np.arange(10), 30))
    out = run_probe(data, test_fraction=0.3)
    assert set(out["r2"]) == set(FEATURES) and all(set(v) == set(TARGETS) for v in out["r2"].values())
    assert out["test_episodes"] == 3 and out["train_frames"] == 210
    assert min(out["r2"]["video"].values()) > 0.95 and max(out["r2"]["state"].values()) < 0.2


def test_collect_replays_the_target_and_reads_the_frame_cache(tmp_path_factory):
    from dynagrasp_data.datasets import dataset_refs
    from dynagrasp_data.stores.frames import FramesConfig, run_cache_frames

    root, _ = build_tiny(tmp_path_factory.getbasetemp() / "dynawm-tiny")
    frames = run_cache_frames(FramesConfig(size=16, root=root, tasks=[TASK], out=tmp_path_factory.mktemp("f16"))).store
    ckpt = save_tiny_dynawm(tmp_path_factory.mktemp("probe") / "m", variant="residual")
    refs = dataset_refs(root, [TASK])
    data = collect(ckpt, refs, frames, every=5)
    n = sum(-(-length // 5) for length in refs[0].episode_lengths)
    assert data.video.shape[0] == data.state.shape[0] == data.target.shape[0] == n
    assert np.isfinite(data.video).all() and len(np.unique(data.episode)) == 2
    speed = np.linalg.norm(data.target[:, 2:], axis=1)
    assert speed.max() > 0.02  # the replayed ball moves (base-2: towards the robot)
    with pytest.raises(Exception, match="size"):
        collect(ckpt, refs, run_cache_frames(FramesConfig(size=32, root=root, tasks=[TASK],
                                                          out=tmp_path_factory.mktemp("f32"))).store)
