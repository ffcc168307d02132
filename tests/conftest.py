import os

os.environ.setdefault("MUJOCO_GL", "egl")
# rich wraps the CLI's output at 80 columns when it is not a terminal: a message with a temporary path in it would
# break where the path's length says (xdist workers' paths are longer), so the tests' consoles are wide
os.environ.setdefault("COLUMNS", "240")

import pytest  # noqa: E402

from dynagrasp_data.sim.env import DynaGraspEnv  # noqa: E402


@pytest.fixture(scope="session")
def env_cache():
    """One environment per task for the whole session (building one costs ~50 ms; tests reset them)."""
    envs: dict[str, DynaGraspEnv] = {}

    def get(name: str, **kw) -> DynaGraspEnv:
        key = name + repr(sorted(kw.items()))
        if key not in envs:
            envs[key] = DynaGraspEnv(name, **kw)
        return envs[key]

    yield get
    for e in envs.values():
        e.close()


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """Two scripted base-2 episodes and one speed-1 episode, collected once (cache, verify tests; the collect tests
    have their own, in ``tests/collect/conftest.py``)."""
    from dynagrasp_data.collect.runner import CollectConfig, collect

    root = tmp_path_factory.mktemp("ds")
    collect(CollectConfig(tasks=["base-2"], episodes=2, root=root))
    collect(CollectConfig(tasks=["speed-1"], episodes=1, root=root))
    return root


@pytest.fixture(scope="session")
def amount_root(tmp_path_factory):
    """One scripted amount-2 episode (two goals in order: the cube, then the ball), collected once."""
    from dynagrasp_data.collect.runner import CollectConfig, collect

    root = tmp_path_factory.mktemp("amount")
    collect(CollectConfig(tasks=["amount-2"], episodes=1, root=root))
    return root


def pytest_configure(config):
    """`make test` runs one xdist worker per core: share the cores out among them. Set in the controller, before the
    workers start (they inherit it), because a plugin (zarr's) has loaded numpy, and with it OpenBLAS's pool, before
    any worker reads this file."""
    workers = getattr(config.option, "numprocesses", None)
    if isinstance(workers, int) and workers > 0 and not os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ.setdefault("OMP_NUM_THREADS", str(max(1, len(os.sched_getaffinity(0)) // workers)))
