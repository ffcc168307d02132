"""Tiny datasets built on the fly: a couple of short base-task episodes per task (~75 steps each)."""

from pathlib import Path

import pytest

from dynagrasp_data.collect.runner import CollectConfig, collect


@pytest.fixture(scope="session")
def tiny_base_root(tmp_path_factory) -> Path:
    """``<root>/base-1`` (2 episodes) and ``<root>/base-2`` (2 episodes), one scripted collection run."""
    root = tmp_path_factory.mktemp("collect") / "root"
    rep = collect(CollectConfig(tasks=["base-1", "base-2"], episodes=2, root=root, workers=1, commit_every_s=0))
    assert [t.saved for t in rep.tasks] == [2, 2]
    return root

