"""``dynagrasp curves``: a run's training curves as one PNG, from its ``metrics.jsonl``; a run without metrics is bad
input."""

import json

from typer.testing import CliRunner

from cli.main import app
from dynagrasp_data.model.train.curves import plot_training_curves

runner = CliRunner()


def _metrics(run, aux: bool = False) -> None:
    run.mkdir(parents=True)
    lines = [{"event": "train", "step": s, "loss": 1.0 / s} for s in range(1, 21)]
    for s in (10, 20):
        val = {"event": "val", "step": s, "pos_mm_dynawm": 5.0 / s, "pos_mm_base": 1.0, "grip_switch_acc_dynawm": 0.5,
               "grip_switch_acc_base": 0.4, "motion_mm": 0.1 * s}
        if aux:
            val["aux_r2"] = {"x": 0.5, "y": 0.6}
        lines += [val, {"event": "closed_loop", "step": s, "episodes": 4, "success_dynawm": 0.5, "success_base": 0.25}]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines) + '{"event": "tr')  # a cut line


def test_the_curves_are_a_png_of_every_logged_channel(tmp_path):
    import matplotlib.image as mpimg

    _metrics(tmp_path / "plain")
    _metrics(tmp_path / "aux", aux=True)
    a = plot_training_curves(tmp_path / "plain", tmp_path / "plain.png")
    b = plot_training_curves(tmp_path / "aux", tmp_path / "out" / "aux.png")
    wa, wb = mpimg.imread(a).shape[1], mpimg.imread(b).shape[1]
    assert wb > wa  # one more panel: the target head's R^2


def test_the_command_writes_beside_the_run_and_refuses_a_folder_without_metrics(tmp_path):
    _metrics(tmp_path / "run")
    r = runner.invoke(app, ["curves", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "run" / "curves.png").stat().st_size > 0
    (tmp_path / "empty").mkdir()
    r = runner.invoke(app, ["curves", str(tmp_path / "empty")])
    assert r.exit_code == 2 and "metrics.jsonl does not exist" in " ".join(r.output.split())
    r = runner.invoke(app, ["curves", str(tmp_path / "run"), "--out", str(tmp_path / "c.gif")])
    assert r.exit_code == 2 and ".png" in r.output
