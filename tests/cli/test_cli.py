import json

import imageio.v3 as iio
import numpy as np
from PIL import Image
from typer.testing import CliRunner

from cli.main import app

runner = CliRunner()


def test_tasks_json_lists_all_32_with_required_fields():
    r = runner.invoke(app, ["tasks", "--json"])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)
    assert len(rows) == 32
    assert {"name", "family", "instruction", "max_steps"} <= set(rows[0])
    assert rows[0]["name"] == "base-1" and rows[0]["max_steps"] == 300


def test_tasks_table_and_family_filter():
    r = runner.invoke(app, ["tasks", "--task", "obstacle"])
    assert r.exit_code == 0
    assert "obstacle-6" in r.stdout and "base-1" not in r.stdout


def test_unknown_task_exits_2_with_suggestion():
    r = runner.invoke(app, ["render", "--task", "obstacel-2"])
    assert r.exit_code == 2
    assert "did you mean" in r.output and "obstacle-2" in r.output
    r = runner.invoke(app, ["tasks", "--task", "sped"])
    assert r.exit_code == 2 and "speed" in r.output


def test_render_png_is_three_tiled_views(tmp_path):
    out = tmp_path / "p.png"
    r = runner.invoke(app, ["render", "--task", "amount-2", "--seed", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    img = np.asarray(Image.open(out))
    assert img.shape == (256, 768, 3)


def test_render_mp4_rollout(tmp_path):
    out = tmp_path / "r.mp4"
    r = runner.invoke(app, ["render", "--task", "base-1", "--out", str(out), "--steps", "12"])
    assert r.exit_code == 0, r.output
    frames = iio.imread(out, plugin="pyav")
    assert frames.shape == (13, 256, 768, 3)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).max() > 30  # the ball moved


def test_render_bad_suffix_exits_2(tmp_path):
    r = runner.invoke(app, ["render", "--task", "base-1", "--out", str(tmp_path / "x.gif")])
    assert r.exit_code == 2 and ".png or .mp4" in r.output
