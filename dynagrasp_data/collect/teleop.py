"""Keyboard teleoperation: key events -> the same 7-D end-effector delta actions the scripted expert emits.

:class:`KeyboardTeleop` is a policy (``reset(obs, info)`` / ``act(obs, info)``) driven by a *key-event source*:
anything with ``poll() -> list[key]`` returning the keys pressed since the last control step (a key held down
arrives repeatedly through the OS's key repeat). Keys are GLFW key codes (what MuJoCo's viewer passes to its
``key_callback``) or, equivalently, one-character strings / names (``"w"``, ``"space"``, ``"enter"``).

=========  ====================================  =========  =========================================
key        action (per event, per control step)  key        action
=========  ====================================  =========  =========================================
W / S      +x / -x (away from / towards robot)   Q / E      rotate about +z / -z
A / D      +y / -y (robot's left / right)        SPACE      toggle the gripper (open <-> closed)
R / F      up / down (+z / -z)                   BACKSPACE  discard this attempt (counted as failed)
                                                 ESC        stop teleoperation (the attempt is dropped)
=========  ====================================  =========  =========================================

Each event moves the target by ``step_m`` (default 0.01 m, 0.3 m/s at 30 Hz) or ``step_rad``; several events
in one step add up (the controller clips at its limits). An episode ends like a scripted one: on success
(kept) or at the task's step limit (failed).

Sources: :class:`ScriptedKeys` replays a list of per-step key lists (tests, demos); :class:`ViewerKeys` opens
MuJoCo's passive viewer on the env (``mujoco.viewer.launch_passive(..., key_callback=...)``), collects its key
presses from the viewer thread, and paces the loop to 30 Hz real time (needs a display).
"""

from __future__ import annotations

import queue
import time
from collections.abc import Iterable, Sequence

import numpy as np

from dynagrasp_data.features import ACTION_DIM, FPS

# GLFW key codes (letters are their upper-case ASCII codes).
KEY_CODES = {
    "space": 32,
    "escape": 256,
    "esc": 256,
    "enter": 257,
    "backspace": 259,
    **{c: ord(c.upper()) for c in "abcdefghijklmnopqrstuvwxyz"},
}
#: key -> (action index, sign); position indices 0..2 move by step_m, rotation 3..5 by step_rad.
MOTION_KEYS = {
    ord("W"): (0, +1),
    ord("S"): (0, -1),
    ord("A"): (1, +1),
    ord("D"): (1, -1),
    ord("R"): (2, +1),
    ord("F"): (2, -1),
    ord("Q"): (5, +1),
    ord("E"): (5, -1),
}
GRIPPER_KEY = KEY_CODES["space"]
DISCARD_KEY = KEY_CODES["backspace"]
QUIT_KEY = KEY_CODES["escape"]


class TeleopDiscard(Exception):
    """The operator discarded the attempt in progress."""


class TeleopQuit(Exception):
    """The operator stopped teleoperation."""


def key_code(key: int | str) -> int:
    """A GLFW key code from a code, a single character or a key name; ``ValueError`` for an unknown key."""
    if isinstance(key, int | np.integer):
        return int(key)
    k = key.lower()
    if k in KEY_CODES:
        return KEY_CODES[k]
    raise ValueError(f"unknown key {key!r} (known: {sorted(KEY_CODES)})")


class KeyboardTeleop:
    """Key events -> actions; a policy with the scripted expert's interface."""

    def __init__(self, source, step_m: float = 0.01, step_rad: float = 0.05):
        if step_m <= 0 or step_rad <= 0:
            raise ValueError(f"step sizes must be positive, got step_m={step_m}, step_rad={step_rad}")
        self.source, self.step_m, self.step_rad = source, step_m, step_rad
        self.gripper = 0.0

    def reset(self, obs=None, info=None) -> None:
        self.gripper = 0.0
        if hasattr(self.source, "reset"):
            self.source.reset(obs, info)

    def action_for(self, keys: Iterable[int | str]) -> np.ndarray:
        """The action for one control step given the key events since the last one (updates the gripper)."""
        a = np.zeros(ACTION_DIM, dtype=np.float32)
        for key in keys:
            code = key_code(key)
            if code in MOTION_KEYS:
                i, sign = MOTION_KEYS[code]
                a[i] += sign * (self.step_m if i < 3 else self.step_rad)
            elif code == GRIPPER_KEY:
                self.gripper = 1.0 - self.gripper
            elif code == DISCARD_KEY:
                raise TeleopDiscard()
            elif code == QUIT_KEY:
                raise TeleopQuit()
        a[6] = self.gripper
        return a

    def act(self, obs=None, info=None) -> np.ndarray:
        return self.action_for(self.source.poll())


class ScriptedKeys:
    """Replays ``steps``: one list of keys per control step; after the script, ``then`` (default: no keys)."""

    def __init__(self, steps: Sequence[Sequence[int | str]], then: Sequence[int | str] = ()):
        self.steps = [list(s) for s in steps]
        self.then = list(then)
        self.i = 0

    def reset(self, obs=None, info=None) -> None:
        self.i = 0

    def poll(self) -> list[int | str]:
        keys = self.steps[self.i] if self.i < len(self.steps) else self.then
        self.i += 1
        return list(keys)


class NoDisplayError(RuntimeError):
    """Keyboard teleop needs a display for MuJoCo's viewer."""


def check_display() -> None:
    """Raise :class:`NoDisplayError` where MuJoCo's viewer cannot open (Linux without DISPLAY / WAYLAND_DISPLAY: GLFW
    would exit the process from C). ``dynagrasp collect --source teleop`` calls it before it creates any dataset."""
    import os
    import sys

    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise NoDisplayError("--source teleop opens MuJoCo's viewer and needs a display (DISPLAY is not set); run it "
                             "on a desktop session or with X forwarding (ssh -X)")


class ViewerKeys:
    """Key presses from MuJoCo's passive viewer on ``env``; ``poll`` also syncs the view and paces to 30 Hz."""

    def __init__(self, env, fps: float = FPS):
        check_display()
        import mujoco.viewer

        self.env, self.period = env, 1.0 / fps
        self._keys: queue.SimpleQueue[int] = queue.SimpleQueue()
        self.viewer = mujoco.viewer.launch_passive(env.model, env.data, key_callback=self._keys.put)
        self._next = time.monotonic()

    def reset(self, obs=None, info=None) -> None:
        self._next = time.monotonic()

    def poll(self) -> list[int]:
        if not self.viewer.is_running():
            return [QUIT_KEY]
        self.viewer.sync()
        self._next += self.period
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            self._next = time.monotonic()
        keys = []
        while not self._keys.empty():
            keys.append(self._keys.get())
        return keys

    def close(self) -> None:
        self.viewer.close()
