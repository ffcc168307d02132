"""Frozen task specifications: what a DynaGrasp-32 task is made of.

A task is data, not code: the scene builder (:mod:`dynagrasp_data.sim.scene`) turns a :class:`TaskSpec` into
a MuJoCo model once, and :mod:`dynagrasp_data.sim.episode` draws one episode's randomization from the
ranges held here. Every randomized quantity is a :class:`Range` (or a tuple of choices) field, so a task's
docstring can name its randomizations without repeating numbers.

Units: metres, seconds, degrees for headings (0 deg = +x, away from the robot; 90 deg = +y, the robot's left).
Positions are in the world frame, whose origin is the robot base on the table top (z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

FAMILIES = ("base", "objects", "obstacle", "environment", "amount", "speed")
Family = Literal["base", "objects", "obstacle", "environment", "amount", "speed"]
Shape = Literal["ball", "cube", "cylinder"]
ObstacleKind = Literal["wall", "post", "ramp"]

#: Named colours (RGBA). Instructions use these names, so every colour a task can show is here.
COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.12, 0.10, 1.0),
    "orange": (0.95, 0.50, 0.08, 1.0),
    "yellow": (0.92, 0.82, 0.10, 1.0),
    "green": (0.15, 0.65, 0.22, 1.0),
    "blue": (0.12, 0.30, 0.85, 1.0),
    "purple": (0.55, 0.20, 0.75, 1.0),
    "pink": (0.95, 0.45, 0.70, 1.0),
    "white": (0.92, 0.92, 0.92, 1.0),
    "black": (0.08, 0.08, 0.08, 1.0),
    "brown": (0.45, 0.28, 0.12, 1.0),
    "tan": (0.76, 0.64, 0.48, 1.0),
    "grey": (0.50, 0.50, 0.52, 1.0),
    "teal": (0.10, 0.55, 0.55, 1.0),
}

#: Basket slots (x, y) on the table, outside every task's motion zone and within the arm's reach.
BASKET_SLOTS: tuple[tuple[float, float], ...] = ((0.24, 0.42), (0.24, -0.42), (0.42, 0.44), (0.42, -0.44))


@dataclass(frozen=True)
class Range:
    """A closed interval ``[lo, hi]`` sampled uniformly; ``lo == hi`` is a constant."""

    lo: float
    hi: float

    def __post_init__(self) -> None:
        if not self.lo <= self.hi:
            raise ValueError(f"Range needs lo <= hi, got ({self.lo}, {self.hi})")

    @property
    def mid(self) -> float:
        return 0.5 * (self.lo + self.hi)

    def __str__(self) -> str:
        return f"{self.lo:g}" if self.lo == self.hi else f"[{self.lo:g}, {self.hi:g}]"


def const(v: float) -> Range:
    return Range(v, v)


@dataclass(frozen=True)
class ObjectSpec:
    """A moving target (or a moving distractor when ``is_target`` is False).

    ``size`` is the radius of a ball or cylinder and the half-edge of a cube; a cylinder stands upright with
    half-height ``size * cylinder_aspect``. The object starts resting on the table at a point drawn from
    ``start_x`` x ``start_y`` and is launched at ``speed`` along ``heading_deg`` on the first physics step.
    """

    shape: Shape
    colors: tuple[str, ...]  # one colour, or the choices drawn per episode
    size: Range
    start_x: Range
    start_y: Range
    heading_deg: Range
    speed: Range
    mass: float = 0.06
    is_target: bool = True
    cylinder_aspect: float = 1.3

    def __post_init__(self) -> None:
        if not self.colors or any(c not in COLORS for c in self.colors):
            raise ValueError(f"object colours must be names from COLORS, got {self.colors!r}")
        if self.size.lo <= 0 or self.size.hi > 0.034:
            raise ValueError(f"object size must be in (0, 0.034] m to fit the 8 cm gripper, got {self.size}")
        if self.speed.lo < 0:
            raise ValueError(f"speed must be >= 0, got {self.speed}")

    @property
    def color(self) -> str:
        """The default (first) colour, used in the task's default instruction."""
        return self.colors[0]

    def noun(self, color: str | None = None) -> str:
        return f"{color or self.color} {self.shape}"


@dataclass(frozen=True)
class BasketSpec:
    """An open box on the table. Its slot is drawn per episode from ``slots`` (indices into ``BASKET_SLOTS``)."""

    color: str
    slots: tuple[int, ...]
    inner: float = 0.13  # inner side length (m)
    height: float = 0.06  # wall height (m)

    def __post_init__(self) -> None:
        if self.color not in COLORS:
            raise ValueError(f"basket colour must be a name from COLORS, got {self.color!r}")
        if not self.slots or any(not 0 <= s < len(BASKET_SLOTS) for s in self.slots):
            raise ValueError(f"basket slots must index BASKET_SLOTS, got {self.slots!r}")


@dataclass(frozen=True)
class ObstacleSpec:
    """A static collision surface. ``wall``: a box of half-sizes ``size`` rotated by ``yaw_deg``; ``post``: a
    cylinder of radius ``size[0]``, half-height ``size[2]``; ``ramp``: a box pitched up by ``pitch_deg`` about the
    axis perpendicular to ``yaw_deg``. ``restitution``-like bounce comes from a stiff, lightly damped contact."""

    kind: ObstacleKind
    pos: tuple[float, float]
    size: tuple[float, float, float]
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    color: str = "white"


@dataclass(frozen=True)
class SceneSpec:
    """Appearance. Each field is the range an episode's value is drawn from (Environment tasks widen them)."""

    light_intensity: Range = const(1.0)  # multiplies the key lights' diffuse colour
    light_tint: tuple[str, ...] = ("white",)  # key-light colour choices ("white" = neutral)
    light_azimuth_deg: Range = const(0.0)  # rotates the key light about the vertical axis
    floor_colors: tuple[str, ...] = ("grey",)
    table_colors: tuple[str, ...] = ("tan",)
    table_checker: bool = False
    distractors: tuple[tuple[Shape, str], ...] = ()  # static (shape, colour) props placed per episode
    arena: bool = False  # low walls around the motion zone: targets keep rebounding inside it

    def __post_init__(self) -> None:
        for c in (*self.light_tint, *self.floor_colors, *self.table_colors, *(c for _, c in self.distractors)):
            if c not in COLORS:
                raise ValueError(f"scene colour must be a name from COLORS, got {c!r}")


@dataclass(frozen=True)
class Goal:
    """Object ``obj`` (index into ``TaskSpec.objects``) belongs in basket ``basket`` (index into ``baskets``)."""

    obj: int
    basket: int


@dataclass(frozen=True)
class SuccessSpec:
    """``lift``: the target's lowest point at least ``lift_height`` above the table top.
    ``place``: every goal's object inside its basket (centre within the inner walls, below the rim, not touching
    a finger) at the same time; if ``ordered``, also first placed in the order of ``goals``."""

    kind: Literal["lift", "place"]
    goals: tuple[Goal, ...] = ()
    ordered: bool = False
    lift_height: float = 0.20

    def __post_init__(self) -> None:
        if self.kind == "place" and not self.goals:
            raise ValueError("a 'place' success rule needs at least one goal")
        if self.kind == "lift" and (self.goals or self.ordered):
            raise ValueError("a 'lift' success rule takes no goals and no order")


@dataclass(frozen=True)
class TaskSpec:
    name: str
    family: Family
    index: int
    objects: tuple[ObjectSpec, ...]
    success: SuccessSpec
    baskets: tuple[BasketSpec, ...] = ()
    obstacles: tuple[ObstacleSpec, ...] = ()
    scene: SceneSpec = field(default_factory=SceneSpec)
    max_steps: int = 300
    motion: str = ""  # one line for humans: how the target moves
    doc: str = ""  # Description / Randomizations / Success, from the task function's docstring

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {self.family!r}")
        if self.name != f"{self.family}-{self.index}":
            raise ValueError(f"task name must be '<family>-<index>', got {self.name!r} for {self.family} {self.index}")
        if not any(o.is_target for o in self.objects):
            raise ValueError(f"{self.name}: at least one object must be a target")
        for g in self.success.goals:
            if not (0 <= g.obj < len(self.objects) and self.objects[g.obj].is_target):
                raise ValueError(f"{self.name}: goal object {g.obj} is not a target object")
            if not 0 <= g.basket < len(self.baskets):
                raise ValueError(f"{self.name}: goal basket {g.basket} does not exist")
        if self.success.kind == "place" and len(self.baskets) < 2:
            raise ValueError(f"{self.name}: placing tasks need more than one basket, so the instruction matters")
        slots = [s for b in self.baskets for s in b.slots]
        if self.baskets and len(set(slots)) < len(self.baskets):
            raise ValueError(f"{self.name}: baskets need at least as many distinct slots as baskets")
        if self.max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")

    @property
    def targets(self) -> tuple[int, ...]:
        return tuple(i for i, o in enumerate(self.objects) if o.is_target)

    @property
    def instruction(self) -> str:
        """The instruction with every object's default colour (episodes may recolour, see ``instruction_for``)."""
        return self.instruction_for([o.color for o in self.objects])

    def instruction_for(self, colors: list[str] | tuple[str, ...]) -> str:
        """The language instruction for an episode whose objects have ``colors``."""
        if self.success.kind == "lift":
            t = self.targets[0]
            return f"pick up the moving {self.objects[t].noun(colors[t])} and lift it"
        parts = [
            f"the {self.objects[g.obj].noun(colors[g.obj])} in the {self.baskets[g.basket].color} basket"
            for g in self.success.goals
        ]
        if len(parts) == 1:
            return f"put {parts[0]}"
        if not self.success.ordered and len({g.basket for g in self.success.goals}) == 1:
            nouns = [f"the {self.objects[g.obj].noun(colors[g.obj])}" for g in self.success.goals]
            return f"put {', '.join(nouns[:-1])} and {nouns[-1]} in the {self.baskets[self.success.goals[0].basket].color} basket"
        if self.success.ordered:
            return "put " + ", then ".join(parts)
        return "put " + ", ".join(parts[:-1]) + " and " + parts[-1]
