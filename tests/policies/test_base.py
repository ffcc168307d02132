import numpy as np
import pytest

from dynagrasp_data.policies import (
    POLICIES,
    ChunkShapeError,
    MissingCheckpointError,
    check_chunk,
    checkpoint_hash,
    resolve_policy_path,
)
from dynagrasp_data.registry import UnknownNameError


def test_registry_holds_the_papers_vlas_and_cpu_baselines():
    assert POLICIES.names() == ["smolvla", "xvla", "pi0", "pi05", "act", "diffusion", "perceived", "reactive", "expert",
                               "random"]
    assert POLICIES.get("smolvla").base_checkpoint == "lerobot/smolvla_base"
    assert POLICIES.get("pi0").fine_epochs == pytest.approx(2.5)
    assert POLICIES.get("act").coarse_epochs == pytest.approx(0.5)
    assert [n for n in POLICIES.names() if not POLICIES.get(n).cacheable] == ["expert", "random"]
    assert [n for n in POLICIES.names() if not POLICIES.get(n).weights] == ["reactive", "expert", "random"]
    with pytest.raises(UnknownNameError, match="did you mean 'smolvla'"):
        POLICIES.get("smolvl")


def test_resolved_policies_carry_their_identity_and_build_in_any_process():
    import pickle

    from dynagrasp_data.policies import resolve_policy

    coarse, fine = resolve_policy("reactive", "coarse"), resolve_policy("reactive", "fine")
    assert (coarse.hash, fine.hash) == ("reactive-noise0.01", "reactive-noise0")
    rebuilt = pickle.loads(pickle.dumps(coarse)).build()  # what a spawned worker does
    assert rebuilt.obs_noise == 0.01 and rebuilt.hash == coarse.hash
    assert resolve_policy("expert", "fine").hash == "expert"
    with pytest.raises(ValueError, match="evaluation-only.*reactive"):
        resolve_policy("random", "coarse", cacheable=True)
    with pytest.raises(ValueError, match="has no weights"):
        resolve_policy("reactive", "coarse", policy_path="lerobot/smolvla_base")


def test_missing_checkpoint_says_how_to_make_one(tmp_path):
    with pytest.raises(MissingCheckpointError, match="dynagrasp finetune-base --vla act --ckpt coarse"):
        resolve_policy_path("act", "coarse", root=tmp_path)
    with pytest.raises(ValueError, match="did you mean 'coarse'"):
        resolve_policy_path("act", "corse", root=tmp_path)
    assert resolve_policy_path("smolvla", "fine", policy_path="lerobot/smolvla_base") == "lerobot/smolvla_base"


def test_check_chunk_refuses_wrong_shapes_and_nan():
    ok = check_chunk(np.zeros((2, 12, 7)), 10, "p")
    assert ok.shape == (2, 10, 7) and ok.dtype == np.float32
    with pytest.raises(ChunkShapeError, match="20-D"):
        check_chunk(np.zeros((2, 10, 20)), 10, "xvla")  # X-VLA's default head
    with pytest.raises(ChunkShapeError, match="8 steps"):
        check_chunk(np.zeros((2, 8, 7)), 10, "p")
    bad = np.zeros((1, 10, 7))
    bad[0, 0, 0] = np.nan
    with pytest.raises(ChunkShapeError, match="NaN"):
        check_chunk(bad, 10, "p")


def test_checkpoint_hash_changes_with_content(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "model.safetensors").write_bytes(b"1234")
    h1 = checkpoint_hash(tmp_path / "a")
    (tmp_path / "a" / "model.safetensors").write_bytes(b"1235")
    assert checkpoint_hash(tmp_path / "a") != h1
