"""``finetune-base --vla perceived``: both parts trained from the recordings, resumable to the same weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors.torch import load_file

from dynagrasp_data.cache.finetune import FinetuneConfig, run_finetune
from dynagrasp_data.policies import checkpoint_hash, resolve_policy

TASKS = ["base-2", "speed-1"]
TINY = {"vla": "perceived", "ckpt": "fine", "tasks": TASKS, "steps": 12, "batch_size": 4, "perception_epochs": 2,
        "resize": 32}


def _weights(model_dir) -> dict:
    return {**load_file(str(model_dir / "model.safetensors")),
            **{f"perception.{k}": v for k, v in load_file(str(model_dir / "perception.safetensors")).items()}}


@pytest.fixture(scope="module")
def trained(tiny_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("perceived")
    return run_finetune(FinetuneConfig(root=tiny_root, out=out, **TINY), log=lambda m: None)


def test_the_checkpoint_holds_both_parts_and_records_how_they_were_trained(trained, tiny_root):
    assert trained.name == "pretrained_model"
    record = json.loads((trained.parent / "training_record.json").read_text())
    assert record["steps"] == 12 and record["hash"] == checkpoint_hash(trained)
    assert [e["epoch"] for e in record["perception"]["history"]] == [1, 2]
    assert record["state_policy"]["setting"]["obs_stride"] == 10 and record["state_policy"]["last_loss"] > 0
    assert not list((trained.parent / "run" / "frames").glob("*.zarr"))  # the views are dropped once trained
    perception = json.loads((trained / "perception.json").read_text())
    assert perception["size"] == 32 and perception["lag"] == 10
    # the labels' scale: the net's outputs are standardised by the training targets' positions (metres)
    assert 0.2 < perception["mean"][0] < 0.9 and 0 < perception["std"][0] < 0.5
    # the checkpoint is a base like any other: resolved by name from the checkpoint root
    ref = resolve_policy("perceived", "fine", checkpoint_root=trained.parent.parent.parent)
    assert ref.path == str(trained) and ref.hash == record["hash"]


def test_a_killed_run_resumes_each_stage_to_the_weights_of_an_uninterrupted_one(trained, tiny_root, tmp_path,
                                                                                 monkeypatch):
    """Killed in the state policy's training (after its step-5 checkpoint), rerun with another budget (refused),
    rerun and killed in the perception net's second epoch, rerun: the weights are those of one clean run."""
    import dynagrasp_data.cache.perceived as perceived

    cfg = {**TINY, "save_every": 5}
    batch, calls = perceived.state_batch, []

    def dies_at_step_8(data, idx):
        calls.append(1)
        if len(calls) == 8:
            raise KeyboardInterrupt
        return batch(data, idx)

    monkeypatch.setattr(perceived, "state_batch", dies_at_step_8)
    with pytest.raises(KeyboardInterrupt):
        run_finetune(FinetuneConfig(root=tiny_root, out=tmp_path, **cfg), log=lambda m: None)
    monkeypatch.setattr(perceived, "state_batch", batch)
    with pytest.raises(ValueError, match="another setting"):
        run_finetune(FinetuneConfig(root=tiny_root, out=tmp_path, **{**cfg, "steps": 13}), log=lambda m: None)

    said = []

    def dies_in_epoch_2(message):
        said.append(message)
        if message.startswith("perception: epoch 2/2"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_finetune(FinetuneConfig(root=tiny_root, out=tmp_path, **cfg), log=dies_in_epoch_2)
    assert "state policy: resuming at step 5 of 12" in said
    said.clear()
    model = run_finetune(FinetuneConfig(root=tiny_root, out=tmp_path, **cfg), log=said.append)
    assert "perception: resuming after epoch 1 of 2" in said and not any(m.startswith("state policy:") for m in said)
    mine, clean = _weights(model), _weights(trained)
    assert mine.keys() == clean.keys()
    for k in clean:
        np.testing.assert_array_equal(mine[k].numpy(), clean[k].numpy(), err_msg=k)
    with pytest.raises(FileExistsError, match="--overwrite"):
        run_finetune(FinetuneConfig(root=tiny_root, out=tmp_path, **cfg), log=lambda m: None)


def test_what_it_does_not_take_is_refused_in_one_line(tmp_path):
    for bad, match in (({"lr": 1e-3}, "--lr is not an option of 'perceived'"),
                       ({"down_dims": (64, 128)}, "--down-dims is not an option of 'perceived'"),
                       ({"perception_epochs": 0}, "--perception-epochs must be >= 1")):
        with pytest.raises(ValueError, match=match):
            FinetuneConfig(vla="perceived", ckpt="fine", out=tmp_path, **bad)
    for bad, match in (({"num_workers": 2}, "--num-workers is not an option"), ({"device": "cuda"}, "on the CPU only")):
        with pytest.raises(ValueError, match=match):
            FinetuneConfig(vla="perceived", ckpt="fine", out=tmp_path, **bad)
    from tests.helpers import save_tiny_perceived, save_tiny_target_diffusion

    with pytest.raises(ValueError, match="is not a perceived checkpoint"):
        FinetuneConfig(vla="perceived", ckpt="fine", out=tmp_path, policy_path=str(save_tiny_target_diffusion(
            tmp_path / "s", 10)))
    with pytest.raises(ValueError, match="is not a perceived checkpoint"):
        FinetuneConfig(vla="perceived", ckpt="fine", out=tmp_path, policy_path="someone/a-diffusion-policy")
    registered = run_finetune(FinetuneConfig(vla="perceived", ckpt="fine", out=tmp_path / "r", policy_path=str(
        save_tiny_perceived(tmp_path / "p", 10))))
    assert (registered / "perception.json").is_file()  # registered whole, and built by name
    assert resolve_policy("perceived", "fine", checkpoint_root=tmp_path / "r").build().frame_offsets == (-20, -10, 0)

    with pytest.raises(ValueError, match="--perception-epochs is not an option of 'diffusion'"):
        FinetuneConfig(vla="diffusion", ckpt="fine", out=tmp_path, perception_epochs=2)
    from dynagrasp_data.cache.perceived import perception_epochs

    assert perception_epochs(FinetuneConfig(vla="perceived", ckpt="fine", out=tmp_path)) == 8
    assert perception_epochs(FinetuneConfig(vla="perceived", ckpt="coarse", out=tmp_path)) == 1


def test_cli_trains_it_and_names_a_bad_option(tiny_root, tmp_path):
    from typer.testing import CliRunner

    from cli.main import app

    r = CliRunner().invoke(app, ["finetune-base", "--vla", "perceived", "--ckpt", "fine", "--lr", "0.001",
                                 "--root", str(tiny_root), "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--lr is not an option of 'perceived'" in r.output
