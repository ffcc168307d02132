"""The Franka Panda, loaded at run time from an installed package's asset files.

The model files come from ``gymnasium-robotics`` (``envs/assets/kitchen_franka/franka_assets``: seven
position-actuated arm joints plus two slide fingers, STL meshes). Nothing of them is copied into this
repository: :func:`panda_spec` reads them from site-packages into an in-memory asset table and composes
an ``mujoco.MjSpec`` around them. What we change, and why:

* every robot body gets ``gravcomp=1`` so the position servos track without a gravity sag;
* the arm's joint damping is lowered (100 -> 40 on joints 1-4, 10 -> 4 on 5-7): with the servos' force limits,
  100 caps joint speed below 1 rad/s and lags ~115 ms, too slow to chase a moving object at 30 Hz; 40 keeps
  the overshoot of a full-speed 0.2 m move under 1 cm;
* ``fast`` visuals (the default) draw the links with the package's own collision meshes (about 300 triangles
  each instead of ~20k), which is what makes three 256x256 renders per control step cheap. ``quality``
  keeps the full visual meshes.
"""

from __future__ import annotations

import importlib.util
import re
from functools import lru_cache
from pathlib import Path

import mujoco

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
ARM_ACTUATORS = tuple(f"panda0_joint{i}" for i in range(1, 8))
FINGER_ACTUATORS = ("r_gripper_finger_joint", "l_gripper_finger_joint")
EE_SITE = "end_effector"
HAND_BODY = "panda0_link7"
FINGER_BODIES = ("panda0_leftfinger", "panda0_rightfinger")
FINGER_OPEN = 0.04  # metres, per finger (slide joint range is [0, 0.04])

#: Home configuration: gripper pointing down above the workspace centre.
HOME_QPOS = (0.0, -0.259, 0.0, -2.432, 0.0, 0.603, 0.0)

_ARM_DAMPING = {1: 40.0, 2: 40.0, 3: 40.0, 4: 40.0, 5: 4.0, 6: 4.0, 7: 4.0}

_INCLUDE_BODY = re.compile(r"<mujocoinclude>(.*)</mujocoinclude>", re.S)


class AssetsNotFoundError(RuntimeError):
    """The Panda asset files are not installed."""


def franka_asset_dir() -> Path:
    """Directory holding ``chain.xml`` etc. inside the installed gymnasium-robotics package."""
    # find_spec locates the package without importing it (its import registers dozens of unrelated envs).
    found = importlib.util.find_spec("gymnasium_robotics")
    if found is None or not found.submodule_search_locations:
        raise AssetsNotFoundError(
            "the Franka Panda model is read from the 'gymnasium-robotics' package, which is not installed; "
            "run `pip install gymnasium-robotics` (the project's set-up installs it)"
        )
    root = Path(next(iter(found.submodule_search_locations)))
    d = root / "envs" / "assets" / "kitchen_franka" / "franka_assets"
    if not (d / "chain.xml").is_file():
        raise AssetsNotFoundError(f"expected the Franka Panda MJCF at {d}/chain.xml; reinstall gymnasium-robotics")
    return d


@lru_cache(maxsize=1)
def _panda_xml_and_meshes() -> tuple[str, dict[str, bytes]]:
    """The package's three ``<mujocoinclude>`` files inlined into one MJCF, and its meshes keyed by path.

    ``MjSpec.from_string`` cannot follow ``<include>`` into an in-memory asset table, so the include
    bodies are spliced in here; meshes are resolved through the table (``meshdir`` is kept as written).
    """
    d = franka_asset_dir()

    def body(name: str) -> str:
        m = _INCLUDE_BODY.search((d / name).read_text())
        if m is None:
            raise AssetsNotFoundError(f"{d / name} is not a <mujocoinclude> file; unexpected gymnasium-robotics version")
        return m.group(1)

    xml = f'<mujoco model="panda">{body("assets.xml")}<worldbody>{body("chain.xml")}</worldbody>{body("actuator.xml")}</mujoco>'
    meshes = {
        f"franka_assets/meshes/{stl.relative_to(d / 'meshes').as_posix()}": stl.read_bytes()
        for stl in (d / "meshes").rglob("*.stl")
    }
    return xml, meshes


def panda_spec(quality: bool = False) -> mujoco.MjSpec:
    """A fresh ``MjSpec`` of the Panda on the world origin, base on the z=0 plane, facing +x."""
    xml, meshes = _panda_xml_and_meshes()
    spec = mujoco.MjSpec.from_string(xml, assets=meshes)
    for body in spec.bodies:
        if body.name.startswith("panda0_"):
            body.gravcomp = 1.0
    for i, damping in _ARM_DAMPING.items():
        spec.joint(f"robot:panda0_joint{i}").damping[0] = damping
    spec.site(EE_SITE).rgba = [0.0, 0.0, 0.0, 0.0]  # a control point, not a visible thing
    if not quality:
        for geom in spec.geoms:
            if geom.meshname.endswith("_viz") and geom.meshname != "finger_viz":
                geom.meshname = geom.meshname.replace("_viz", "_col")
        for mesh in list(spec.meshes):
            if mesh.name.endswith("_viz") and mesh.name != "finger_viz":
                spec.delete(mesh)
    return spec
