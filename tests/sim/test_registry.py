import re
from collections import Counter

import pytest

from dynagrasp_data.registry import UnknownNameError
from dynagrasp_data.sim.tasks import get_task, select_tasks, task_names
from dynagrasp_data.sim.tasks.spec import COLORS, FAMILIES, BasketSpec, Goal, ObjectSpec, Range, SuccessSpec, TaskSpec

PAPER_FAMILY_SIZES = {"base": 2, "objects": 6, "obstacle": 6, "environment": 6, "amount": 6, "speed": 6}


def test_registry_has_the_papers_32_tasks_in_six_families():
    names = task_names()
    assert len(names) == 32
    assert Counter(get_task(n).family for n in names) == PAPER_FAMILY_SIZES
    assert names[:3] == ["base-1", "base-2", "objects-1"] and names[-1] == "speed-6"


@pytest.mark.parametrize("name", task_names())
def test_spec_is_documented_and_consistent(name):
    spec = get_task(name)
    for section in ("Description:", "Randomizations:", "Success:"):
        assert section in spec.doc
    assert spec.motion and spec.max_steps >= 300
    # The instruction names the target objects and baskets that exist in the scene.
    text = spec.instruction
    for g in spec.success.goals:
        assert spec.objects[g.obj].noun() in text
        assert f"{spec.baskets[g.basket].color} basket" in text
    for word in re.findall(r"the (\w+) (ball|cube|cylinder)", text):
        assert word[0] in COLORS
    if spec.family == "base":
        assert spec.success.kind == "lift" and spec.success.lift_height == pytest.approx(0.20)
    else:
        assert spec.success.kind == "place" and len(spec.baskets) >= 2


def test_amount_tasks_have_two_or_three_targets_and_some_order():
    amount = [get_task(n) for n in select_tasks("amount")]
    assert all(len(s.success.goals) in (2, 3) and len(s.targets) in (2, 3) for s in amount)
    assert any(s.success.ordered for s in amount) and not all(s.success.ordered for s in amount)
    ordered = next(s for s in amount if s.success.ordered)
    assert ", then " in ordered.instruction


def test_speed_tasks_ranges_span_at_least_2x():
    for n in select_tasks("speed"):
        r = get_task(n).objects[0].speed
        assert r.hi / r.lo >= 2.0, n


def test_unknown_task_suggests_near_names():
    with pytest.raises(UnknownNameError) as e:
        get_task("obstacle-22")
    assert "obstacle-2" in e.value.suggestions
    assert "did you mean" in str(e.value)
    with pytest.raises(UnknownNameError) as e:
        select_tasks("spead")
    assert "speed" in e.value.suggestions


def test_select_tasks_by_family_list_and_all():
    assert select_tasks("base") == ["base-1", "base-2"]
    assert select_tasks("base-2,speed-1,base-2") == ["base-2", "speed-1"]
    assert len(select_tasks("all")) == 32


def test_specs_validate_their_fields():
    with pytest.raises(ValueError, match="lo <= hi"):
        Range(1.0, 0.0)
    with pytest.raises(ValueError, match="colours"):
        ObjectSpec("ball", ("mauve",), Range(0.02, 0.02), Range(0.5, 0.5), Range(0, 0), Range(0, 0), Range(0.1, 0.1))
    ball = ObjectSpec("ball", ("red",), Range(0.02, 0.02), Range(0.5, 0.5), Range(0, 0), Range(0, 0), Range(0.1, 0.1))
    with pytest.raises(ValueError, match="more than one basket"):
        TaskSpec("objects-9", "objects", 9, (ball,), SuccessSpec("place", (Goal(0, 0),)), baskets=(BasketSpec("green", (0,)),))
    with pytest.raises(ValueError, match="family"):
        TaskSpec("cooking-1", "cooking", 1, (ball,), SuccessSpec("lift"))
    assert set(FAMILIES) == set(PAPER_FAMILY_SIZES)
