"""Bad input over every command: exit 2, a one-line message that names the bad value, no traceback, and the
collection root the command was pointed at left exactly as it was."""

import json

import pytest
from typer.testing import CliRunner

from cli.main import app

runner = CliRunner()


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """A collection root with one base-2 episode, a plain file, an empty file and a folder that is no dataset."""
    from dynagrasp_data.collect.runner import CollectConfig, collect

    tmp = tmp_path_factory.mktemp("bad-input")
    root = tmp / "data"
    collect(CollectConfig(tasks=["base-2"], episodes=1, root=root))
    (tmp / "file.txt").write_text("not a directory")
    (tmp / "empty.jsonl").write_text("")
    from dynagrasp_data.cache.job import CacheConfig, run_cache

    run_cache(CacheConfig(vla="reactive", ckpt="coarse", root=root, tasks=["base-2"], out=tmp / "caches"))
    (tmp / "binary.jsonl").write_bytes(bytes(range(256)) * 4)
    import shutil

    shutil.copytree(root, tmp / "damaged")  # the same dataset with half of its frame table cut away
    table = next((tmp / "damaged" / "base-2" / "data").rglob("*.parquet"))
    table.write_bytes(table.read_bytes()[: table.stat().st_size // 2])
    (tmp / "folder").mkdir()
    (tmp / "folder" / "x.txt").write_text("x")
    # what a collection killed before its first episode leaves: the metadata of a dataset with no episodes
    (tmp / "unborn" / "base-2" / "meta").mkdir(parents=True)
    info = json.loads((root / "base-2" / "meta" / "info.json").read_text())
    info.update(total_episodes=0, total_frames=0, total_tasks=0)
    (tmp / "unborn" / "base-2" / "meta" / "info.json").write_text(json.dumps(info))
    side = json.loads((root / "base-2" / "meta" / "dynagrasp.json").read_text())
    (tmp / "unborn" / "base-2" / "meta" / "dynagrasp.json").write_text(json.dumps({**side, "episodes": []}))
    return {"root": str(root), "file": str(tmp / "file.txt"), "empty": str(tmp / "empty.jsonl"),
            "folder": str(tmp / "folder"), "missing": str(tmp / "missing"), "tmp": str(tmp),
            "unborn": str(tmp / "unborn"), "binary": str(tmp / "binary.jsonl"), "damaged": str(tmp / "damaged")}


R = ["--root", "{root}", "--task", "base-2"]
CASES = [
    # (id, argv, what the message must name)
    ("render unknown task", ["render", "--task", "obstacel-2"], "obstacle-2"),
    ("render negative seed", ["render", "--task", "base-1", "--seed", "-1"], "--seed"),
    ("render bad suffix", ["render", "--task", "base-1", "--out", "{tmp}/x.gif"], ".png or .mp4"),
    ("render out under a file", ["render", "--task", "base-1", "--out", "{file}/x.png"], "file.txt"),
    ("render zero steps", ["render", "--task", "base-1", "--out", "{tmp}/x.mp4", "--steps", "0"], "--steps"),
    ("tasks unknown family", ["tasks", "--task", "sped"], "speed"),
    ("collect unknown task", ["collect", "--task", "nope-1", "--root", "{root}"], "nope-1"),
    ("collect zero episodes", ["collect", *R, "--episodes", "0"], "--episodes"),
    ("collect negative episodes", ["collect", *R, "--episodes", "-2"], "--episodes"),
    ("collect commit-every nan", ["collect", *R, "--commit-every", "nan"], "--commit-every"),
    ("collect commit-every negative", ["collect", *R, "--commit-every", "-5"], "--commit-every"),
    ("collect root is a file", ["collect", "--task", "base-2", "--root", "{file}"], "file.txt"),
    ("collect zero workers", ["collect", *R, "--workers", "0"], "--workers"),
    ("collect unknown codec", ["collect", *R, "--vcodec", "divx"], "divx"),
    ("collect negative seed start", ["collect", *R, "--seed-start", "-1"], "--seed-start"),
    ("collect unknown source", ["collect", *R, "--source", "robot"], "robot"),
    ("collect recovery without dynawm", ["collect", *R, "--source", "recovery"], "--dynawm"),
    ("collect recovery missing dynawm", ["collect", *R, "--source", "recovery", "--dynawm", "{missing}"], "missing"),
    ("collect recovery no checkpoint", ["collect", *R, "--source", "recovery", "--dynawm", "{folder}"], "folder"),
    ("collect dynawm without recovery", ["collect", *R, "--dynawm", "{folder}"], "--source recovery"),
    ("collect recovery bad takeover", ["collect", *R, "--source", "recovery", "--dynawm", "{folder}", "--takeover",
                                       "9:x"], "--takeover"),
    ("collect recovery empty takeover", ["collect", *R, "--source", "recovery", "--dynawm", "{folder}", "--takeover",
                                         "30:10"], "--takeover"),
    ("info missing root", ["info", "--root", "{missing}"], "missing"),
    ("info root is a file", ["info", "--root", "{file}"], "file.txt"),
    ("verify missing path", ["verify", "{missing}"], "missing"),
    ("verify a plain folder", ["verify", "{folder}"], "folder"),
    ("finetune unknown policy", ["finetune-base", "--vla", "gpt5", *R], "gpt5"),
    ("finetune unknown ckpt", ["finetune-base", "--vla", "act", "--ckpt", "medium", *R], "medium"),
    ("finetune privileged policy", ["finetune-base", "--vla", "reactive", *R], "reactive"),
    ("finetune zero batch", ["finetune-base", "--vla", "act", *R, "--batch-size", "0"], "batch_size"),
    ("finetune zero steps", ["finetune-base", "--vla", "act", *R, "--steps", "0"], "steps"),
    ("finetune long history", ["finetune-base", "--vla", "diffusion", *R, "--obs-steps", "9"], "--obs-steps"),
    ("finetune act history", ["finetune-base", "--vla", "act", *R, "--obs-stride", "10"], "not an option of 'act'"),
    ("finetune missing init", ["finetune-base", "--vla", "diffusion", *R, "--init-from", "/no/such"],
     "--init-from /no/such does not exist"),
    ("finetune init and register", ["finetune-base", "--vla", "act", *R, "--init-from", "a/b", "--policy-path", "a/b"],
     "pass only one"),
    ("finetune negative epochs", ["finetune-base", "--vla", "act", *R, "--epochs", "-1"], "epochs"),
    ("finetune zero save-every", ["finetune-base", "--vla", "act", *R, "--save-every", "0"], "save_every"),
    ("finetune zero keep-checkpoints", ["finetune-base", "--vla", "act", *R, "--keep-checkpoints", "0"], "keep-checkpoints"),
    ("finetune device gpu", ["finetune-base", "--vla", "act", *R, "--device", "gpu"], "gpu"),
    ("finetune device cuda", ["finetune-base", "--vla", "act", *R, "--device", "cuda", "--out", "{tmp}/ck"], "cuda"),
    ("finetune missing policy path", ["finetune-base", "--vla", "act", "--policy-path", "{missing}", "--out",
                                      "{tmp}/ck1"], "missing"),
    ("finetune data folder as policy", ["finetune-base", "--vla", "act", "--policy-path", "{root}", "--out",
                                        "{tmp}/ck2"], "pretrained"),
    ("finetune bad hub id", ["finetune-base", "--vla", "act", "--policy-path", "not a/hub id!", "--out", "{tmp}/ck3"],
     "hub id"),
    ("finetune resize on act", ["finetune-base", "--vla", "act", *R, "--resize", "96"], "--resize"),
    ("finetune down-dims not ints", ["finetune-base", "--vla", "diffusion", *R, "--down-dims", "a,b"], "--down-dims"),
    ("finetune out is a file", ["finetune-base", "--vla", "act", *R, "--out", "{file}"], "file.txt"),
    ("cache unknown policy", ["cache-chunks", "--vla", "gpt5", *R], "gpt5"),
    ("cache unknown ckpt", ["cache-chunks", "--vla", "reactive", "--ckpt", "x", *R], "'x'"),
    ("cache rows per shard not a multiple of 64", ["cache-chunks", "--vla", "reactive", *R, "--rows-per-shard", "100"],
     "--rows-per-shard"),
    ("cache missing root", ["cache-chunks", "--vla", "reactive", "--root", "{missing}", "--task", "base-2"],
     "missing"),
    ("cache unknown task", ["cache-chunks", "--vla", "reactive", "--root", "{root}", "--task", "nope-1"], "nope-1"),
    ("cache zero batch", ["cache-chunks", "--vla", "reactive", *R, "--batch-size", "0"], "batch"),
    ("cache out under a file", ["cache-chunks", "--vla", "reactive", *R, "--out", "{file}/s.zarr"], "file.txt"),
    ("cache missing policy path", ["cache-chunks", "--vla", "act", *R, "--policy-path", "{missing}"], "missing"),
    ("cache act without checkpoint", ["cache-chunks", "--vla", "act", *R, "--checkpoints", "{folder}"],
     "finetune-base"),
    ("frames size too small", ["cache-frames", "--size", "3", *R], "--size"),
    ("frames zero workers", ["cache-frames", "--size", "16", *R, "--workers", "0"], "--workers"),
    ("frames unknown compression", ["cache-frames", "--size", "16", *R, "--compression", "lz4"], "lz4"),
    ("frames missing root", ["cache-frames", "--size", "16", "--root", "{missing}", "--task", "base-2"], "missing"),
    ("train unknown policy", ["train", "--vla", "gpt5", *R], "gpt5"),
    ("train unknown size", ["train", "--vla", "reactive", *R, "--size", "huge"], "huge"),
    ("train unknown variant", ["train", "--vla", "reactive", *R, "--variant", "magic"], "magic"),
    ("train unknown precision", ["train", "--vla", "reactive", *R, "--precision", "fp8"], "--precision"),
    ("train zero steps", ["train", "--vla", "reactive", *R, "--steps", "0"], "steps"),
    ("train zero batch", ["train", "--vla", "reactive", *R, "--batch-size", "0"], "batch"),
    ("train negative lr", ["train", "--vla", "reactive", *R, "--lr", "-1"], "lr"),
    ("train zero stride", ["train", "--vla", "reactive", *R, "--frame-stride", "0"], "stride"),
    ("train negative latency", ["train", "--vla", "reactive", *R, "--latency-steps", "-1"], "latency"),
    ("train val fraction 1.5", ["train", "--vla", "reactive", *R, "--val-fraction", "1.5"], "val"),
    ("train missing store", ["train", "--vla", "reactive", *R, "--cache", "{missing}/s.zarr"], "chunk store"),
    ("train out is a file", ["train", "--vla", "reactive", *R, "--out", "{file}"], "file.txt"),
    ("train negative closed-loop", ["train", "--vla", "reactive", *R, "--closed-loop-every", "-1"], "closed"),
    ("eval unknown policy", ["eval", "--vla", "gpt5", "--task", "base-2"], "gpt5"),
    ("eval zero episodes", ["eval", "--vla", "reactive", "--task", "base-2", "--episodes", "0"], "--episodes"),
    ("eval negative latency", ["eval", "--vla", "reactive", "--task", "base-2", "--latency-steps", "-1"], "latency"),
    ("eval latency beyond episode", ["eval", "--vla", "reactive", "--task", "base-2", "--latency-steps", "1000",
                                     "--max-steps", "20"], "latency"),
    ("eval missing dynawm", ["eval", "--vla", "reactive", "--task", "base-2", "--dynawm", "{missing}"], "missing"),
    ("eval device gpu", ["eval", "--vla", "reactive", "--task", "base-2", "--device", "gpu"], "gpu"),
    ("eval device cuda", ["eval", "--vla", "reactive", "--task", "base-2", "--device", "cuda"], "cuda"),
    ("eval unknown split", ["eval", "--vla", "reactive", "--task", "base-2", "--split", "eval"], "eval"),
    ("eval retest off the test split", ["eval", "--vla", "reactive", "--task", "base-2", "--retest", "why"], "--retest"),
    ("eval unknown sampling", ["eval", "--vla", "reactive", "--task", "base-2", "--sampling", "magic"], "magic"),
    ("eval unknown gripper", ["eval", "--vla", "reactive", "--task", "base-2", "--gripper", "magic"], "magic"),
    ("eval unknown base gripper", ["eval", "--vla", "reactive", "--task", "base-2", "--base-gripper", "magic"],
     "magic"),
    ("eval zero workers", ["eval", "--vla", "reactive", "--task", "base-2", "--workers", "0"], "--workers"),
    ("eval zero envs per worker", ["eval", "--vla", "reactive", "--task", "base-2", "--envs-per-worker", "0"],
     "--envs-per-worker"),
    ("eval out is a file", ["eval", "--vla", "reactive", "--task", "base-2", "--out", "{file}"], "file.txt"),
    ("report missing results", ["report", "--results", "{missing}"], "missing"),
    ("report empty results", ["report", "--results", "{empty}", "--out", "{tmp}/rep"], "empty.jsonl"),
    ("report out is a file", ["report", "--results", "{empty}", "--out", "{file}"], "file.txt"),
    ("probe missing run", ["probe", "--dynawm", "{missing}", "--root", "{root}", "--task", "base-2"], "missing"),
    # a dataset whose collection stopped before its first episode (it was a TypeError traceback)
    ("cache-frames no episodes", ["cache-frames", "--size", "16", "--root", "{unborn}", "--task", "base-2",
                                  "--out", "{tmp}/f"], "no episodes yet"),
    ("cache-chunks no episodes", ["cache-chunks", "--vla", "reactive", "--root", "{unborn}", "--task", "base-2",
                                  "--out", "{tmp}/c"], "dynagrasp collect --task base-2"),
    ("finetune-base no episodes", ["finetune-base", "--vla", "act", "--root", "{unborn}", "--task", "base-2",
                                   "--out", "{tmp}/ft"], "no episodes yet"),
    # outputs where nothing can be written, damaged inputs, inputs of the wrong kind (each was a traceback)
    ("collect root under /proc", ["collect", "--task", "base-2", "--root", "/proc/dynagrasp"], "nothing can be written"),
    ("render out under /proc", ["render", "--task", "base-1", "--out", "/proc/dynagrasp.png"], "nothing can be written"),
    ("eval out under /proc", ["eval", "--vla", "expert", "--task", "base-2", "--out", "/proc/dynagrasp"],
     "nothing can be written"),
    ("report out under /proc", ["report", "--results", "{empty}", "--out", "/proc/dynagrasp"], "nothing can be written"),
    ("train init-from no checkpoint", ["train", "--vla", "reactive", *R, "--cache", "{tmp}/caches/reactive-coarse.zarr",
                                       "--init-from", "{folder}", "--out", "{tmp}/t"], "--init-from {folder}"),
    ("report binary results", ["report", "--results", "{binary}", "--out", "{tmp}/rep2"], "not a results file"),
    ("cache-chunks damaged dataset", ["cache-chunks", "--vla", "reactive", "--root", "{damaged}", "--task", "base-2",
                                      "--out", "{tmp}/c2"], "unreadable parquet"),
    ("cache-chunks policy path is no checkpoint", ["cache-chunks", "--vla", "act", "--policy-path", "{root}", *R,
                                                   "--out", "{tmp}/c3"], "not a LeRobot pretrained model"),
    # laying out a dataset LeRobot's edit tools wrote
    ("split-tasks not a dataset", ["split-tasks", "{folder}", "--root", "{tmp}/laid"], "not a LeRobot dataset"),
    ("split-tasks dataset is a file", ["split-tasks", "{file}", "--root", "{tmp}/laid"], "not a directory"),
    ("split-tasks root holds the task", ["split-tasks", "{root}/base-2", "--root", "{root}"], "already exist"),
    ("split-tasks root under a file", ["split-tasks", "{root}/base-2", "--root", "{file}/laid"], "file.txt"),
    ("split-tasks root under /proc", ["split-tasks", "{root}/base-2", "--root", "/proc/laid"], "nothing can be written"),
]


def _listing(root: str) -> list:
    from pathlib import Path

    return sorted((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in Path(root).rglob("*") if p.is_file())


@pytest.mark.parametrize(("argv", "names"), [pytest.param(a, n, id=i) for i, a, n in CASES])
def test_bad_input_exits_2_naming_it(env, argv, names):
    before = _listing(env["root"])
    r = runner.invoke(app, [a.format(**env) for a in argv])
    out = " ".join(r.output.split())  # rich wraps long lines
    assert r.exit_code == 2, f"exit {r.exit_code}: {r.output}{r.exception!r}"
    assert names.format(**env) in out, out
    assert "Traceback" not in r.output
    assert _listing(env["root"]) == before  # the collection root is untouched


def test_the_table_is_large():
    assert len(CASES) >= 60


def test_a_long_message_stays_on_one_line(env):
    """The error is printed unwrapped (rich would break it at the terminal's width), so the fix it names, a path or a
    command, can be copied whole."""
    root = env["tmp"] + "/" + "/".join(["deep" * 10] * 8)  # longer than the tests' 240 columns (conftest.py)
    r = runner.invoke(app, ["cache-frames", "--size", "16", "--root", root, "--task", "base-2"])
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert root in lines[0] and "`dynagrasp collect --task base-2`" in lines[0]
