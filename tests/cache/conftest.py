import pytest


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """Two scripted base-2 episodes and one speed-1 episode, collected once for the cache tests."""
    from dynagrasp_data.collect.runner import CollectConfig, collect

    root = tmp_path_factory.mktemp("ds")
    collect(CollectConfig(tasks=["base-2"], episodes=2, root=root))
    collect(CollectConfig(tasks=["speed-1"], episodes=1, root=root))
    return root
