import pytest

from tests.helpers import save_tiny_dynawm


@pytest.fixture(scope="session")
def tiny_dynawm(tmp_path_factory):
    return save_tiny_dynawm(tmp_path_factory.mktemp("dynawm") / "tiny")

