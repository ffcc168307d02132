import pytest
import torch

from dynagrasp_data.devices import check_device


def test_cpu_is_always_there_and_bad_names_are_refused():
    assert check_device("cpu") == "cpu"
    with pytest.raises(ValueError, match="'gpu' is not a torch device"):
        check_device("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            check_device("cuda:0")
