"""``bench/gpu_check.py``, the prepared GPU check, runs end to end here at a small size on the CPU (on a GPU machine
it runs the paper size on CUDA): every step prints its figures, and a device that is not there is one line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "gpu_check.py"


@pytest.mark.slow
def test_the_gpu_check_runs_every_step_on_a_small_size():
    r = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--size", "debug", "--batches", "2,4",
                        "--steps", "1", "--repeats", "1", "--episodes", "1"], capture_output=True, text=True,
                       timeout=600, env={**os.environ, "MUJOCO_GL": "egl"})
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    out = r.stdout
    for line in ("device: cpu", "train batch   4 bf16", "bf16 / fp32 step time", "chunk batch 16",
                 "per-episode cost at batch 16 / batch 1", "--smolvla PATH", "episodes/s"):
        assert line in out, (line, out)


def test_a_missing_device_is_one_line_and_exit_2():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    r = subprocess.run([sys.executable, str(SCRIPT), "--device", "cuda"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "no CUDA device" in r.stderr and "Traceback" not in r.stderr, r.stderr
