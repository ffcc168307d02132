"""``finetune-base --vla perceived``: both parts trained from the recordings, resumable to the same weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dynagrasp_data.cache.finetune import FinetuneConfig, run_finetune
from dynagrasp_data.cache.perceived import PERCEPTION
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


def test_finite_velocity_is_what_the_base_computes_from_the_positions_it_is_shown():
    """The table of :func:`finite_velocity` (the reference of the velocity error training reports, and what the
    experiment that trained on it fed) sampled as training samples is what evaluation feeds the policy from the
    frames it renders (t - 2 lag, t - lag, t, clamped to the episode's first), not the simulator's true velocity."""
    from dynagrasp_data.cache.perceived import finite_velocity, state_batch
    from dynagrasp_data.policies.lerobot import history_frames
    from dynagrasp_data.policies.perceived import task_state

    lag, rng = 10, np.random.default_rng(0)
    lengths = [35, 50]  # two episodes, the second starting at frame 35
    start = np.repeat(np.cumsum([0] + lengths[:-1]), lengths)
    end = np.repeat(np.cumsum(lengths), lengths)
    target = rng.normal(size=(sum(lengths), 6)).astype(np.float32)  # true x, y, vx, vy, basket x, y
    labelled = finite_velocity(target, start, lag)
    np.testing.assert_array_equal(labelled[:, [0, 1, 4, 5]], target[:, [0, 1, 4, 5]])
    assert not np.allclose(labelled[:, 2:4], target[:, 2:4])
    data = {"state": np.zeros((len(target), 9), np.float32), "target": labelled,
            "action": np.zeros((len(target), 7), np.float32), "text": np.array(["t"] * len(target)),
            "start": start, "end": end}
    pos = target[:, [0, 1, 4, 5]]
    for first, length in zip([0, 35], lengths, strict=True):
        for t in range(length - 1):  # evaluation at step t of the episode: what chunk() feeds the policy
            shown = pos[first + np.array(history_frames(t, (-2 * lag, -lag, 0)))]  # (3, 4)
            fed = np.stack([task_state(shown[1], shown[0], lag), task_state(shown[2], shown[1], lag)])  # (2, 6)
            trained_on = state_batch(data, np.array([first + t]))["observation.environment_state"][0].numpy()
            np.testing.assert_allclose(trained_on, fed, atol=1e-5)
    np.testing.assert_array_equal(labelled[[0, 35], 2:4], 0)  # an episode's first frame has no motion yet


def test_the_checkpoint_holds_both_parts_and_records_how_they_were_trained(trained, tiny_root):
    assert trained.name == "pretrained_model"
    record = json.loads((trained.parent / "training_record.json").read_text())
    assert record["steps"] == 12 and record["hash"] == checkpoint_hash(trained)
    assert [e["epoch"] for e in record["perception"]["history"]] == [1, 2]
    assert record["state_policy"]["setting"]["obs_stride"] == 10 and record["state_policy"]["last_loss"] > 0
    assert not list((trained.parent / "run" / "frames").glob("*.zarr"))  # the views are dropped once trained
    # the state policy's weights are the moving average of its training's (not its last step's)
    saved, kept = torch.load(trained.parent / "run" / "state" / "train_state.pt", weights_only=False), _weights(trained)
    unet = [k for k in saved["ema"] if "unet." in k and saved["ema"][k].is_floating_point()]
    assert unet and all(torch.equal(kept[k], saved["ema"][k]) for k in unet)
    assert any(not torch.equal(saved["ema"][k], saved["model"][k]) for k in unet)
    assert record["state_policy"]["ema"] == {"power": 0.75, "max_decay": 0.9999}
    setting = json.loads((trained.parent / "run" / "setting.json").read_text())
    assert setting["state_policy"]["ema"] == record["state_policy"]["ema"] and setting["init_from"] is None
    perception = json.loads((trained / "perception.json").read_text())
    assert perception["size"] == 32 and perception["lag"] == 10
    assert perception["gripper"] == "binary" and perception["state_input"] is PERCEPTION["state_input"]
    assert perception["basket"] == "held"  # an inference field: in the checkpoint, not the training setting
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



def test_a_run_directory_from_before_the_views_only_net_is_refused_as_another_setting(trained, tiny_root, tmp_path):
    """A run made before ``state_input`` and ``gripper`` were fields (its setting lacks them: it read the state and gave
    raw commands) is not resumed into today's checkpoint: refused in one line before any stage runs."""
    import shutil

    dest = tmp_path / "perceived" / "fine"
    shutil.copytree(trained.parent / "run", dest / "run")
    setting = json.loads((dest / "run" / "setting.json").read_text())
    assert setting["gripper"] == "binary" and setting["perception"]["state_input"] is False
    del setting["gripper"], setting["perception"]["state_input"]
    (dest / "run" / "setting.json").write_text(json.dumps(setting))
    said = []
    with pytest.raises(ValueError, match="another setting"):
        run_finetune(FinetuneConfig(root=tiny_root, out=tmp_path, **TINY), log=said.append)
    assert not said

def test_the_sampler_is_written_as_the_checkpoint_is_assembled_and_a_run_from_before_it_resumes(trained, tiny_root,
                                                                                                   tmp_path):
    """The checkpoint samples with 20 DDIM steps unless ``--inference-steps`` says; sampling is not training, so a run
    whose setting still holds the old 5 steps (an earlier sampling default) resumes: no stage retrains, the weights are the same
    and only the assembled config differs. More steps than the training timesteps are refused before any stage."""
    import shutil

    from dynagrasp_data.cache.perceived import INFERENCE_STEPS

    assert INFERENCE_STEPS == 20 and json.loads((trained / "config.json").read_text())["num_inference_steps"] == 20
    assert json.loads((trained.parent / "training_record.json").read_text())["inference_steps"] == 20
    dest = tmp_path / "perceived" / "fine"
    shutil.copytree(trained.parent / "run", dest / "run")
    setting = json.loads((dest / "run" / "setting.json").read_text())
    assert "num_inference_steps" not in setting["state_policy"]
    setting["state_policy"]["num_inference_steps"] = 5
    (dest / "run" / "setting.json").write_text(json.dumps(setting))
    said = []
    model = run_finetune(FinetuneConfig(root=tiny_root, out=tmp_path, inference_steps=3, **TINY), log=said.append)
    assert not any(m.startswith(("state policy: step", "perception: epoch")) for m in said)
    assert json.loads((model / "config.json").read_text())["num_inference_steps"] == 3
    mine, clean = _weights(model), _weights(trained)
    assert all(torch.equal(mine[k], clean[k]) for k in clean) and checkpoint_hash(model) != checkpoint_hash(trained)
    with pytest.raises(ValueError, match="--inference-steps 101 exceeds the state policy's 100"):
        run_finetune(FinetuneConfig(root=tiny_root, out=tmp_path / "x", inference_steps=101, **TINY), log=said.append)
    assert not (tmp_path / "x" / "perceived" / "fine" / "run").exists()


def test_init_from_starts_both_parts_from_a_checkpoint_and_keeps_its_words(trained, tiny_root, tmp_path):
    """The coarse checkpoint started from another one (a pretrained start): one step away from its weights, where a
    run from scratch is anywhere; its instruction words and input size kept; the start recorded."""
    import shutil

    from safetensors.torch import save_file

    start = tmp_path / "start"  # the trained checkpoint, its weights moved far from any seed's initialisation
    shutil.copytree(trained, start)
    for name in ("model.safetensors", "perception.safetensors"):
        moved = {k: v + 0.5 * torch.randn(v.shape, generator=torch.Generator().manual_seed(1)) if v.is_floating_point()
                 else v for k, v in load_file(str(start / name)).items()}
        save_file(moved, str(start / name))
    one_step = {**TINY, "ckpt": "coarse", "steps": 1, "perception_epochs": 1, "resize": None, "tasks": ["speed-1"]}
    started = run_finetune(FinetuneConfig(root=tiny_root, out=tmp_path / "a", init_from=str(start), **one_step),
                           log=lambda m: None)
    scratch = run_finetune(FinetuneConfig(root=tiny_root, out=tmp_path / "b", **{**one_step, "resize": 32}),
                           log=lambda m: None)
    init, mine, theirs = _weights(start), _weights(started), _weights(scratch)
    for part in ("unet.", "perception."):
        keys = [k for k in init if part in k and init[k].is_floating_point() and init[k].numel() > 64
                and theirs[k].shape == init[k].shape]  # (a net from scratch on fewer tasks reads fewer words)
        moved = max(float((mine[k] - init[k]).abs().max()) for k in keys)
        apart = max(float((theirs[k] - init[k]).abs().max()) for k in keys)
        assert moved < 0.1 * apart, (part, moved, apart)
    config = json.loads((started / "config.json").read_text())
    assert config["instruction_vocab"] == json.loads((trained / "config.json").read_text())["instruction_vocab"]
    assert json.loads((started / "perception.json").read_text())["size"] == 32  # taken from the checkpoint
    record = json.loads((started.parent / "training_record.json").read_text())
    assert record["init_from"]["hash"] == checkpoint_hash(start)
    setting = json.loads((started.parent / "run" / "setting.json").read_text())
    assert setting["init_from"] == checkpoint_hash(start)  # a rerun from another start is refused
    with pytest.raises(ValueError, match="--resize 64 differs"):
        FinetuneConfig(root=tiny_root, out=tmp_path, init_from=str(trained), **{**one_step, "resize": 64})
    from tests.helpers import save_tiny_perceived

    with pytest.raises(ValueError, match="of another setting"):
        FinetuneConfig(root=tiny_root, out=tmp_path, init_from=str(save_tiny_perceived(tmp_path / "p", 10)), **one_step)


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


def test_a_multi_goal_task_trains_on_the_goal_being_worked_on_and_every_goal_slot(amount_root, tmp_path):
    """amount-2 (the cube, then the ball): the state policy's task state is the cube's until it is placed, then the
    ball's, each with its own basket; the perception net learns both slots (the third, absent, only as absent) and
    ends with finite weights (absent slots carry no position labels)."""
    from dynagrasp_data.cache.perceived import load_table
    from dynagrasp_data.datasets import dataset_refs
    from dynagrasp_data.stores.targets import TargetsConfig, TargetStore, run_cache_targets

    refs = dataset_refs(amount_root, ["amount-2"])
    store = TargetStore.open(run_cache_targets(TargetsConfig(root=amount_root, tasks=["amount-2"], out=tmp_path)).store)
    data = load_table(refs, store.path)
    lab, placed, basket = store.read("amount-2"), store.placed("amount-2")[:, 0], store.baskets("amount-2")[0]
    assert 0 < placed.sum() < len(placed)
    np.testing.assert_array_equal(data["target"][~placed, :4], lab[~placed, 0])
    np.testing.assert_array_equal(data["target"][placed, :4], lab[placed, 1])
    np.testing.assert_array_equal(data["target"][~placed, 4:], np.broadcast_to(basket[0], ((~placed).sum(), 2)))
    np.testing.assert_array_equal(data["target"][placed, 4:], np.broadcast_to(basket[1], (placed.sum(), 2)))
    assert (data["present"] == [True, True, False]).all()

    model = run_finetune(FinetuneConfig(root=amount_root, out=tmp_path / "ck", **{**TINY, "tasks": ["amount-2"]}),
                         log=lambda m: None)
    perception = json.loads((model / "perception.json").read_text())
    assert perception["goals"] == 3 and {"cube", "ball", "then"} <= set(perception["vocab"])
    assert all(torch.isfinite(v).all() for v in _weights(model).values())
    record = json.loads((model.parent / "training_record.json").read_text())["perception"]
    assert record["frame_stride"] == PERCEPTION["frame_stride"] and record["history"][-1]["loss"] > 0


def test_a_checkpoint_changed_since_training_is_refused_before_its_weights_are_read(trained, tiny_root, tmp_path):
    """The hash in ``training_record.json`` is checked at every load: a flipped byte (same length) in either part's
    weights is refused by building the policy, and by ``cache-chunks`` and ``eval`` in one line (exit 2)."""
    import shutil

    from typer.testing import CliRunner

    from cli.main import app
    from dynagrasp_data.policies import DamagedCheckpointError

    root = tmp_path / "ck"
    shutil.copytree(trained.parent, root / "perceived" / "fine", ignore=shutil.ignore_patterns("run"))
    resolve_policy("perceived", "fine", checkpoint_root=root).build()  # intact
    for name in ("model.safetensors", "perception.safetensors"):
        f = root / "perceived" / "fine" / "pretrained_model" / name
        good = f.read_bytes()
        bad = bytearray(good)
        bad[-64:-56] = bytes(b ^ 0xFF for b in bad[-64:-56])
        f.write_bytes(bytes(bad))
        with pytest.raises(DamagedCheckpointError, match="training_record.json describes"):
            resolve_policy("perceived", "fine", checkpoint_root=root).build()
        f.write_bytes(good)
    f.write_bytes(bytes(bad))
    runner = CliRunner()
    for args in (["cache-chunks", "--root", str(tiny_root), "--out", str(tmp_path / "c")],
                 ["eval", "--episodes", "1", "--out", str(tmp_path / "e")]):
        r = runner.invoke(app, [*args, "--vla", "perceived", "--ckpt", "fine", "--task", "speed-1", "--checkpoints",
                                str(root)])
        assert r.exit_code == 2 and "training_record.json describes" in r.output, r.output
        assert "Traceback" not in r.output
