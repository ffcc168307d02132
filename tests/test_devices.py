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


def test_closed_loop_regeneration_makes_every_tensor_on_dynawms_device(tmp_path):
    """DynaWM in the loop (per-episode noise, several episodes in one pass, each sampling mode): no tensor on torch's
    default device, which is ``meta`` here, so one left there meets the CPU model's and fails (on a GPU it would
    be a CPU tensor beside a CUDA model)."""
    import numpy as np

    from dynagrasp_data.eval.loop import DynaWMRef, Regenerator
    from tests.helpers import save_tiny_dynawm

    for variant in ("full", "residual", "direct-start"):
        path = save_tiny_dynawm(tmp_path / variant, variant=variant, random_head=True)
        for sampling in ("episode", "fresh", "zero"):
            regen = Regenerator(DynaWMRef.resolve(str(path), sampling=sampling))
            base = np.zeros((2, 10, 7), np.float32)
            video = np.zeros((2, 3, 5, 3, 16, 16), np.uint8) if regen.needs_images else None
            torch.set_default_device("meta")
            try:
                states = [regen.new_state(s) for s in (0, 1)]
                out = regen.regenerate_many(states, base, video, np.zeros((2, 9), np.float32))
            finally:
                torch.set_default_device(None)
            assert out.shape == (2, 10, 7) and np.isfinite(out).all(), (variant, sampling)
