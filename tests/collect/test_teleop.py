"""Keyboard teleop: the key -> action mapping, and a scripted key sequence recording an episode."""

import numpy as np
import pytest

from dynagrasp_data.collect.recorder import feature_mismatch, read_info
from dynagrasp_data.collect.runner import CollectConfig, collect
from dynagrasp_data.collect.teleop import KeyboardTeleop, ScriptedKeys, TeleopDiscard, TeleopQuit, key_code
from tests.helpers import sidecar


def test_key_mapping():
    tel = KeyboardTeleop(ScriptedKeys([]), step_m=0.01, step_rad=0.05)
    np.testing.assert_allclose(tel.action_for(["w", "a", "r"]), [0.01, 0.01, 0.01, 0, 0, 0, 0])
    np.testing.assert_allclose(tel.action_for(["s", "s", "d", "f", "q"]), [-0.02, -0.01, -0.01, 0, 0, 0.05, 0])
    np.testing.assert_allclose(tel.action_for([ord("E")]), [0, 0, 0, 0, 0, -0.05, 0])  # GLFW codes work too
    assert tel.action_for(["space"])[6] == 1.0  # toggles closed ...
    assert tel.action_for([])[6] == 1.0  # ... and stays closed
    assert tel.action_for([32])[6] == 0.0  # ... until toggled open
    with pytest.raises(TeleopDiscard):
        tel.action_for(["backspace"])
    with pytest.raises(TeleopQuit):
        tel.action_for([key_code("esc")])
    with pytest.raises(ValueError, match="unknown key"):
        key_code("f13")


def test_scripted_keys_replay_then_idle():
    src = ScriptedKeys([["w"], [], ["a", "space"]])
    assert [src.poll() for _ in range(5)] == [["w"], [], ["a", "space"], [], []]
    src.reset()
    assert src.poll() == ["w"]


class KeyBot:
    """A key-event source that presses what an operator watching base-2's ball would: hover over it, descend,
    close (SPACE), lift. It reads the ball and the controller's target from the env, nothing else."""

    def __init__(self, env):
        self.env = env

    def reset(self, obs=None, info=None):
        self.phase, self.t = "hover", 0

    def poll(self):
        env = self.env
        ball, ee, target = env.data.xpos[env.ids.object_bodies[0]], env.data.site_xpos[env.ids.ee_site], env.controller.target_pos
        if self.phase == "hover":
            goal = np.array([ball[0], ball[1], 0.12])
            if np.linalg.norm(ball[:2] - ee[:2]) < 0.01:
                self.phase = "descend"
        elif self.phase == "descend":
            goal = np.array([ball[0], ball[1], max(ball[2] + 0.022, 0.046)])
            if abs(ee[2] - goal[2]) < 0.006:
                self.phase = "close"
                return ["space"]
        elif self.phase == "close":
            self.t += 1
            goal = np.array([ball[0], ball[1], target[2]])
            if self.t >= 8:
                self.phase = "lift"
        else:
            goal = np.array([target[0], target[1], 0.4])
        keys = []
        for i, (pos, neg) in enumerate([("w", "s"), ("a", "d"), ("r", "f")]):
            e = goal[i] - target[i]
            keys += [pos if e > 0 else neg] * int(min(2, round(abs(e) / 0.01)))
        return keys


def test_teleop_with_scripted_keys_records_an_episode(tmp_path, tiny_base_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "tele"
    rep = collect(CollectConfig(tasks=["base-2"], episodes=1, root=root, source="teleop"), key_source=KeyBot)
    assert rep.tasks[0].saved == 1 and rep.tasks[0].failures == 0 and not rep.stopped
    sc = sidecar(root / "base-2")
    assert sc["episodes"][0]["source"] == "teleop" and sc["episodes"][0]["seed"] == 0
    # The same features as a scripted dataset, and it loads.
    info, scripted = read_info(root / "base-2"), read_info(tiny_base_root / "base-2")
    assert feature_mismatch(info["features"]) == []
    assert {k: v["shape"] for k, v in info["features"].items()} == {k: v["shape"] for k, v in scripted["features"].items()}
    ds = LeRobotDataset("dynagrasp/base-2", root=root / "base-2")
    assert len(ds) == sc["episodes"][0]["length"]
    grip = np.stack(ds.hf_dataset.with_format("numpy")["action"])[:, 6]
    assert grip[0] == 0.0 and grip[-1] == 1.0  # it closed the gripper on the ball
    moves = np.stack(ds.hf_dataset.with_format("numpy")["action"])[:, :3]
    off_grid = np.abs(np.abs(moves)[..., None] - np.array([0.0, 0.01, 0.02])).min(axis=-1)
    assert off_grid.max() < 1e-6  # whole key steps, nothing else


class DiscardThenQuit:
    """First attempt: BACKSPACE at its second step; second attempt: ESC at once."""

    attempts = 0

    def __init__(self, env):
        pass

    def reset(self, obs=None, info=None):
        DiscardThenQuit.attempts += 1
        self.i = 0

    def poll(self):
        self.i += 1
        if DiscardThenQuit.attempts == 1:
            return ["backspace"] if self.i == 2 else ["r"]
        return ["esc"]


def test_teleop_discard_is_a_failure_and_esc_stops(tmp_path):
    rep = collect(CollectConfig(tasks=["base-2"], episodes=1, root=tmp_path / "r", source="teleop"), key_source=DiscardThenQuit)
    assert rep.stopped and rep.tasks[0].saved == 0 and rep.tasks[0].failures == 1
    sc = sidecar(tmp_path / "r" / "base-2")
    assert sc["episodes"] == [] and sc["failed"] == [{"seed": 0, "steps": 1, "source": "teleop"}]
    # The quit attempt (seed 1) is not recorded: a later run tries seed 1 again.
    assert read_info(tmp_path / "r" / "base-2")["total_episodes"] == 0


def test_viewer_source_needs_a_display(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from cli.main import app

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    root = tmp_path / "root"
    r = CliRunner().invoke(app, ["collect", "--task", "base-2", "--root", str(root), "--source", "teleop"])
    assert r.exit_code == 2 and "needs a display" in " ".join(r.output.split())
    assert not root.exists()  # refused before any dataset was created
