"""``dynagrasp collect`` / ``dynagrasp info`` from the command line: bad input exits 2 and destroys nothing."""

import json
import shutil

from typer.testing import CliRunner

from cli.main import app
from dynagrasp_data.collect.recorder import dir_size, read_info
from dynagrasp_data.sim.tasks import task_names

runner = CliRunner()


def out(r) -> str:
    return " ".join(r.output.split())  # rich wraps long lines at the test terminal's width


def snapshot(path):
    return {p.relative_to(path).as_posix(): p.stat().st_mtime_ns for p in path.rglob("*") if p.is_file()}


def test_unknown_task_suggests_and_exits_2(tmp_path):
    r = runner.invoke(app, ["collect", "--task", "obstacel-2", "--root", str(tmp_path / "r")])
    assert r.exit_code == 2 and "did you mean" in out(r) and "obstacle-2" in out(r)
    r = runner.invoke(app, ["collect", "--task", "obstacle", "--root", str(tmp_path / "r"), "--vcodec", "vp9"])
    assert r.exit_code == 2 and "vcodec" in out(r)
    r = runner.invoke(app, ["collect", "--task", "base-2", "--root", str(tmp_path / "r"), "--seed-start", "1000000"])
    assert r.exit_code == 2 and "collection range" in out(r)
    assert not (tmp_path / "r").exists()  # nothing created for bad input


def test_root_that_is_a_file_exits_2(tmp_path):
    f = tmp_path / "data.txt"
    f.write_text("not a directory")
    for cmd in (["collect", "--task", "base-2"], ["info"]):
        r = runner.invoke(app, [*cmd, "--root", str(f)])
        assert r.exit_code == 2 and "is a file" in out(r)
    assert f.read_text() == "not a directory"


def test_dataset_with_other_features_is_refused_untouched(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    other = LeRobotDataset.create(
        "someone/else",
        fps=30,
        root=tmp_path / "base-2",
        features={"observation.state": {"dtype": "float32", "shape": (6,), "names": None}},
        use_videos=False,
    )
    other.finalize()
    before = snapshot(tmp_path / "base-2")
    r = runner.invoke(app, ["collect", "--task", "base-2", "--root", str(tmp_path), "--episodes", "1"])
    assert r.exit_code == 2
    assert "other features" in out(r) and "observation.state" in out(r) and "missing feature" in out(r)
    assert snapshot(tmp_path / "base-2") == before


def test_foreign_dataset_and_codec_change_are_refused(tiny_base_root, tmp_path):
    shutil.copytree(tiny_base_root / "base-2", tmp_path / "base-2")
    before = snapshot(tmp_path / "base-2")
    r = runner.invoke(app, ["collect", "--task", "base-2", "--root", str(tmp_path), "--vcodec", "av1"])
    assert r.exit_code == 2 and "--vcodec h264" in out(r)
    (tmp_path / "base-2/meta/dynagrasp.json").rename(tmp_path / "sidecar.json")
    r = runner.invoke(app, ["collect", "--task", "base-2", "--root", str(tmp_path)])
    assert r.exit_code == 2 and "not written by dynagrasp collect" in out(r)
    (tmp_path / "sidecar.json").rename(tmp_path / "base-2/meta/dynagrasp.json")
    assert snapshot(tmp_path / "base-2") == before
    (tmp_path / "speed-1").mkdir()
    (tmp_path / "speed-1" / "notes.txt").write_text("mine")
    r = runner.invoke(app, ["collect", "--task", "speed-1", "--root", str(tmp_path), "--overwrite"])
    assert r.exit_code == 2 and "not a LeRobot dataset" in out(r)
    assert (tmp_path / "speed-1" / "notes.txt").read_text() == "mine"


def test_collect_resume_and_overwrite(tiny_base_root, tmp_path):
    shutil.copytree(tiny_base_root / "base-2", tmp_path / "base-2")
    # Asking for what is already there does nothing; asking for more continues the seed sequence.
    r = runner.invoke(app, ["collect", "--task", "base-2", "--root", str(tmp_path), "--episodes", "2"])
    assert r.exit_code == 0, r.output
    assert read_info(tmp_path / "base-2")["total_episodes"] == 2
    r = runner.invoke(app, ["collect", "--task", "base-2", "--root", str(tmp_path), "--episodes", "3"])
    assert r.exit_code == 0, r.output
    seeds = [e["seed"] for e in json.loads((tmp_path / "base-2/meta/dynagrasp.json").read_text())["episodes"]]
    assert seeds == [0, 1, 2] and "3/3" in out(r) and "steps/s" in out(r)
    # --overwrite starts over.
    r = runner.invoke(app, ["collect", "--task", "base-2", "--root", str(tmp_path), "--episodes", "1", "--overwrite"])
    assert r.exit_code == 0, r.output
    assert read_info(tmp_path / "base-2")["total_episodes"] == 1


def test_info_counts_and_paper_totals(tiny_base_root, tmp_path):
    r = runner.invoke(app, ["info", "--root", str(tiny_base_root), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    rows = {t["task"]: t for t in s["tasks"]}
    assert set(rows) == {"base-1", "base-2"} and "paper" not in s
    for name, row in rows.items():
        info = read_info(tiny_base_root / name)
        assert row["episodes"] == 2 and row["frames"] == info["total_frames"] and row["images"] == 3 * info["total_frames"]
        assert row["bytes"] == dir_size(tiny_base_root / name) and row["instructions"] == 1 and row["note"] == ""
    assert s["families"]["base"]["episodes"] == 4 and s["total"]["images"] == 3 * s["total"]["frames"]
    r = runner.invoke(app, ["info", "--root", str(tiny_base_root)])
    assert r.exit_code == 0 and "per family" in out(r) and "base-2" in out(r)
    # All 32 tasks present (metadata only): the paper's totals appear beside ours.
    for name in task_names():
        (tmp_path / name / "meta").mkdir(parents=True)
        info = {
            "total_episodes": 50,
            "total_frames": 15_000,
            "total_tasks": 1,
            "fps": 30,
            "features": {f"observation.images.{c}": {"dtype": "video"} for c in ("front", "side", "wrist")},
        }
        (tmp_path / name / "meta/info.json").write_text(json.dumps(info))
    r = runner.invoke(app, ["info", "--root", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert "1,600" in out(r) and "~510,000" in out(r) and "~1,530,000" in out(r) and "1,440,000" in out(r)
    s = json.loads(runner.invoke(app, ["info", "--root", str(tmp_path), "--json"]).stdout)
    assert s["paper"]["episodes"] == 1600 and s["total"]["episodes"] == 1600 and len(s["families"]) == 6
    assert all(t["note"] == "not written by dynagrasp collect" for t in s["tasks"])


def test_av1_collection(tmp_path):
    r = runner.invoke(app, ["collect", "--task", "base-2", "--root", str(tmp_path), "--episodes", "1", "--vcodec", "av1"])
    assert r.exit_code == 0, r.output
    feats = read_info(tmp_path / "base-2")["features"]
    assert feats["observation.images.wrist"]["info"]["video.codec"] == "av1"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    assert LeRobotDataset("dynagrasp/base-2", root=tmp_path / "base-2")[0]["observation.images.front"].shape == (3, 256, 256)
