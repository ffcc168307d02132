"""The eval job: sanity bases, determinism (same seeds, workers), latency in the outputs, resume, videos, DynaWM dirs."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from dynagrasp_data.eval.job import RECORD_FIELDS, EvalConfig, ResultsMismatchError, comparable, prepare_eval, run_eval
from dynagrasp_data.model.dynawm import MissingDynaWMError, find_dynawm_dir
from dynagrasp_data.seeds import DEV_SEEDS
from tests.helpers import check_progress, save_tiny_dynawm


def records(out):
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


def test_expert_succeeds_random_never(tmp_path):
    tasks = ["base-1", "objects-2", "obstacle-2"]
    ok = run_eval(EvalConfig(vla="expert", tasks=tasks, episodes=2, out=tmp_path / "expert"))
    base = ok.summary["arms"]["base"]
    assert base["overall"]["successes"] >= 5 and base["overall"]["episodes"] == 6
    rs = records(tmp_path / "expert")
    assert [r["seed"] for r in rs] == [DEV_SEEDS.start, DEV_SEEDS.start + 1] * 3
    assert set(rs[0]) == set(RECORD_FIELDS) and all(r["arm"] == "base" and r["vla"] == "expert" for r in rs)
    speeds = [r["target_speed"] for r in rs]
    assert all(0.0 < s < 0.5 for s in speeds) and len(set(speeds)) == 6

    bad = run_eval(EvalConfig(vla="random", tasks=["base-1", "objects-2"], episodes=2, out=tmp_path / "random"))
    assert bad.summary["arms"]["base"]["overall"]["successes"] == 0
    assert all(r["steps"] == 300 or r["task"] != "base-1" for r in records(tmp_path / "random"))


def test_videos_of_the_first_episodes_mark_the_outcome(tmp_path):
    import av

    out = run_eval(EvalConfig(vla="expert", tasks=["base-1"], episodes=2, videos=1, out=tmp_path / "v"))
    first, second = out.records
    assert first["video"] == f"videos/base/base-1-{DEV_SEEDS.start}-{'success' if first['success'] else 'failure'}.mp4"
    assert second["video"] is None and len(list((tmp_path / "v" / "videos" / "base").iterdir())) == 1
    with av.open(str(tmp_path / "v" / first["video"])) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == first["steps"] + 1 + 20 and frames[0].shape == (256, 768, 3)  # every step + the end card
    border = frames[-1][:4, 300:400].reshape(-1, 3).mean(0)
    assert (border[1] > 150 and border[0] < 80) if first["success"] else (border[0] > 150 and border[1] < 80)


def test_same_seeds_same_results_reactive(tmp_path):
    kw = dict(vla="reactive", ckpt="coarse", tasks=["base-1", "speed-2"], episodes=2, max_steps=90)
    a = run_eval(EvalConfig(**kw, out=tmp_path / "a"))
    b = run_eval(EvalConfig(**kw, out=tmp_path / "b"))
    assert [comparable(r) for r in a.records] == [comparable(r) for r in b.records]
    assert len({r["steps"] for r in a.records}) > 1  # the episodes are not all the same
    fine = run_eval(EvalConfig(**{**kw, "ckpt": "fine"}, out=tmp_path / "fine"))
    assert [r["steps"] for r in fine.records] != [r["steps"] for r in a.records]  # the noise does something


def test_same_seeds_same_results_with_dynawm_and_latency_recorded(tmp_path, tiny_dynawm):
    kw = dict(vla="reactive", ckpt="fine", tasks=["speed-1"], episodes=2, max_steps=30, dynawm=tiny_dynawm, also_base=True,
              latency_steps=2)
    a = run_eval(EvalConfig(**kw, out=tmp_path / "a"))
    b = run_eval(EvalConfig(**kw, out=tmp_path / "b"))
    assert [comparable(r) for r in a.records] == [comparable(r) for r in b.records]
    assert [r["arm"] for r in a.records] == ["base", "dynawm"] * 2
    dyn = [r for r in a.records if r["arm"] == "dynawm"]
    assert all(r["dynawm_variant"] == "full" and r["dynawm_ms"] > 0 and len(r["dynawm_hash"]) == 64 for r in dyn)
    assert all(r["latency_steps"] == 2 and r["n_action_steps"] == 5 and r["chunks"] == 5 for r in a.records)
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["config"]["setting"]["latency_steps"] == 2
    assert summary["config"]["setting"]["dynawm"]["hash"] == dyn[0]["dynawm_hash"]
    assert summary["arms"]["dynawm"]["timing"]["dynawm_share"] > 0 and "comparison" in summary


def test_workers_two_equal_workers_one(tmp_path, tiny_dynawm):
    kw = dict(vla="reactive", ckpt="coarse", tasks=["base-2", "speed-3"], episodes=2, max_steps=25, dynawm=tiny_dynawm,
              also_base=True)
    one = run_eval(EvalConfig(**kw, out=tmp_path / "one", workers=1))
    two = run_eval(EvalConfig(**kw, out=tmp_path / "two", workers=2))
    assert len(one.records) == 8
    assert [comparable(r) for r in one.records] == [comparable(r) for r in two.records]
    assert (tmp_path / "one" / "summary.json").is_file()
    s1, s2 = (json.loads((tmp_path / d / "summary.json").read_text())["arms"] for d in ("one", "two"))
    assert {a: s1[a]["tasks"] for a in s1} == {a: s2[a]["tasks"] for a in s2}


def test_resume_runs_only_what_is_missing_and_refuses_another_setting(tmp_path):
    kw = dict(vla="random", tasks=["base-1"], max_steps=10, out=tmp_path / "r")
    assert run_eval(EvalConfig(**kw, episodes=2)).ran == 2
    events = []
    again = run_eval(EvalConfig(**kw, episodes=3), on_event=events.append)
    assert again.ran == 1 and [r["seed"] for r in again.records] == [DEV_SEEDS.start + i for i in range(3)]
    start = check_progress(events, "eval")  # the resumed episodes are done from the start and handed to the display
    assert (start["done"], start["total"], len(start["records"])) == (2, 3, 2) and events[-1]["done"] == 3
    assert [e["record"]["seed"] for e in events if e["event"] == "episode"] == [DEV_SEEDS.start + 2]
    assert run_eval(EvalConfig(**kw, episodes=3)).ran == 0
    with pytest.raises(ResultsMismatchError, match="latency_steps"):
        run_eval(EvalConfig(**kw, episodes=3, latency_steps=1))
    assert run_eval(EvalConfig(**kw, episodes=1, latency_steps=1, overwrite=True)).ran == 1
    assert len(records(tmp_path / "r")) == 1


def test_a_resume_with_nothing_to_run_leaves_the_results_byte_for_byte(tmp_path, monkeypatch):
    import dynagrasp_data.eval.results as results

    clock = iter(f"2026-01-0{d}T00:00:00+00:00" for d in range(1, 10))
    monkeypatch.setattr(results, "utc_now", lambda: next(clock))
    kw = dict(vla="random", tasks=["base-1"], max_steps=10, out=tmp_path / "r")
    run_eval(EvalConfig(**kw, episodes=1))
    files = {n: (tmp_path / "r" / n).read_bytes() for n in ("config.json", "episodes.jsonl", "summary.json")}
    stamp = json.loads(files["config.json"])["updated"]
    assert run_eval(EvalConfig(**kw, episodes=1)).ran == 0
    assert {n: (tmp_path / "r" / n).read_bytes() for n in files} == files
    assert run_eval(EvalConfig(**kw, episodes=2)).ran == 1  # an episode added: stamped again, in both files
    config = json.loads((tmp_path / "r" / "config.json").read_text())
    assert config["updated"] > stamp and config["episodes"] == 2
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["config"] == config


def test_config_lists_each_machine_that_ran_episodes_once(tmp_path, monkeypatch):
    import dynagrasp_data.devices as devices
    from dynagrasp_data.devices import machine

    kw = dict(vla="random", tasks=["base-1"], max_steps=10, out=tmp_path / "r")
    here = machine()
    run_eval(EvalConfig(**kw, episodes=1))
    config = lambda: json.loads((tmp_path / "r" / "config.json").read_text())  # noqa: E731
    assert config()["machines"] == [here]
    old = config()
    del old["machines"]  # a row written before the field: a resume with nothing to run leaves it so
    (tmp_path / "r" / "config.json").write_text(json.dumps(old))
    run_eval(EvalConfig(**kw, episodes=1))
    assert "machines" not in config()
    run_eval(EvalConfig(**kw, episodes=2))  # more episodes, same machine: listed once
    assert config()["machines"] == [here]
    other = {**here, "cpu_capability": "AVX512" if here["cpu_capability"] != "AVX512" else "AVX2"}
    monkeypatch.setattr(devices, "machine", lambda: other)
    run_eval(EvalConfig(**kw, episodes=2))  # nothing to run on the other machine: not listed
    assert config()["machines"] == [here]
    run_eval(EvalConfig(**kw, episodes=3))  # resumed there: the row holds episodes of both
    assert config()["machines"] == [here, other]
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["config"]["machines"] == [here, other]


def test_base_gripper_is_part_of_the_setting_and_older_results_were_raw(tmp_path):
    kw = dict(vla="random", tasks=["base-1"], max_steps=10, out=tmp_path / "r")
    assert run_eval(EvalConfig(**kw, episodes=1)).ran == 1
    cfg_file = tmp_path / "r" / "config.json"
    meta = json.loads(cfg_file.read_text())
    assert meta["setting"]["base_gripper"] == "raw"
    del meta["setting"]["base_gripper"]  # as written before the option existed
    cfg_file.write_text(json.dumps(meta))
    assert run_eval(EvalConfig(**kw, episodes=2)).ran == 1  # resumes: those results executed the raw commands
    with pytest.raises(ResultsMismatchError, match="base_gripper"):
        run_eval(EvalConfig(**kw, episodes=2, base_gripper="hysteresis"))
    grip = records(run_eval(EvalConfig(**{**kw, "out": tmp_path / "h"}, episodes=1, base_gripper="hysteresis")).out)
    assert grip[0]["seed"] == DEV_SEEDS.start and not grip[0]["success"] and grip[0]["gripper"] == "hysteresis"
    assert [r["gripper"] for r in records(tmp_path / "r")] == ["raw", "raw"]
    # a uniform random gripper is half-closed on almost every step; its decision never is
    assert records(tmp_path / "r")[1]["gripper_partial"] > 0.9 and grip[0]["gripper_partial"] == 0.0


def test_wait_history_is_part_of_the_setting_and_older_results_did_not_wait(tmp_path, tiny_dynawm):
    kw = dict(vla="reactive", ckpt="fine", tasks=["speed-1"], max_steps=12, dynawm=tiny_dynawm, out=tmp_path / "r")
    first = run_eval(EvalConfig(**kw, episodes=1)).records
    meta_file = tmp_path / "r" / "config.json"
    meta = json.loads(meta_file.read_text())
    assert meta["setting"]["dynawm"]["wait_history"] is False and first[0]["wait_history"] is False
    del meta["setting"]["dynawm"]["wait_history"]  # as written before the option existed
    meta_file.write_text(json.dumps(meta))
    assert len(run_eval(EvalConfig(**kw, episodes=2)).records) == 2  # the same setting: resumed
    with pytest.raises(ResultsMismatchError, match="wait_history"):
        run_eval(EvalConfig(**kw, episodes=2, wait_history=True))
    waited = run_eval(EvalConfig(**{**kw, "out": tmp_path / "w"}, episodes=1, wait_history=True)).records
    assert waited[0]["wait_history"] is True and waited[0]["seed"] == first[0]["seed"]
    assert waited[0]["chunks"] == first[0]["chunks"] and waited[0]["dynawm_ms"] > 0  # regenerated from step 4 on
    assert first[0]["dynawm_chunks"] == first[0]["chunks"] == 3 and waited[0]["dynawm_chunks"] == 2


def test_config_validation(tmp_path):
    with pytest.raises(ValueError, match="development range"):
        EvalConfig(vla="random", seed_start=0)
    with pytest.raises(ValueError, match="n_action_steps"):
        EvalConfig(vla="random", n_action_steps=0)
    with pytest.raises(ValueError, match="also_base"):
        EvalConfig(vla="random", also_base=True)
    with pytest.raises(KeyError, match="did you mean 'reactive'"):
        EvalConfig(vla="reactiv")
    assert EvalConfig(vla="act", latency_steps=2).out.name == "act-coarse-base-k2"
    assert EvalConfig(vla="act", base_gripper="hysteresis").out.name == "act-coarse-base-basegrip"
    with pytest.raises(ValueError, match="--base-gripper"):
        EvalConfig(vla="random", base_gripper="binary")
    assert EvalConfig(vla="act", dynawm=Path("runs/act-coarse-full")).out == Path("results/act-coarse-dynawm-full")
    assert EvalConfig(vla="act", dynawm=Path("runs/act-coarse-full"), wait_history=True).out.name == \
        "act-coarse-dynawm-full-waithist"
    with pytest.raises(ValueError, match="--wait-history is a DynaWM setting"):
        EvalConfig(vla="act", wait_history=True)


def test_dynawm_found_in_a_run_dir_and_checked_against_the_base(tmp_path, tiny_dynawm):
    run = tmp_path / "runs" / "reactive-fine-full"
    save_tiny_dynawm(run / "checkpoints" / "step-0000010")
    os.symlink("step-0000010", run / "checkpoints" / "last")
    (run / "run.json").write_text("{}")
    d = find_dynawm_dir(run)
    assert d == run / "checkpoints" / "last"
    plan = prepare_eval(EvalConfig(vla="reactive", ckpt="fine", dynawm=run, out=tmp_path / "o"))
    assert plan.dynawm.name == "reactive-fine-full@step-0000010" and plan.dynawm.variant == "full"
    # the model dir itself, and a run dir with one checkpoint and no `last`
    assert find_dynawm_dir(tiny_dynawm) == tiny_dynawm
    other = tmp_path / "other"
    save_tiny_dynawm(other / "deep" / "ckpt")
    assert find_dynawm_dir(other) == other / "deep" / "ckpt"
    save_tiny_dynawm(other / "deep" / "ckpt2")
    with pytest.raises(MissingDynaWMError, match="holds 2 DynaWM checkpoints"):
        find_dynawm_dir(other)
    with pytest.raises(MissingDynaWMError, match="does not exist"):
        find_dynawm_dir(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingDynaWMError, match="holds no DynaWM checkpoint"):
        find_dynawm_dir(tmp_path / "empty")
    # trained on another base policy's chunks: refused unless asked for
    prov = {"store_provenance": {"policy": {"name": "act", "ckpt": "coarse", "hash": "ab" * 32}}}
    (run / "checkpoints" / "step-0000010" / "provenance.json").write_text(json.dumps(prov))
    with pytest.raises(ValueError, match="trained on the chunks of act coarse"):
        prepare_eval(EvalConfig(vla="reactive", ckpt="fine", dynawm=run, out=tmp_path / "o"))
    plan = prepare_eval(EvalConfig(vla="reactive", ckpt="fine", dynawm=run, out=tmp_path / "o", allow_base_mismatch=True))
    assert plan.dynawm.trained_on["name"] == "act"
    # named hashes are shown whole: reactive coarse vs fine no longer both read "reactive-noi"
    prov["store_provenance"]["policy"] = {"name": "reactive", "ckpt": "coarse", "hash": "reactive-noise0.01"}
    (run / "checkpoints" / "step-0000010" / "provenance.json").write_text(json.dumps(prov))
    with pytest.raises(ValueError, match=r"reactive coarse \(checkpoint reactive-noise0.01\), not of reactive fine "
                                         r"\(reactive-noise0\)"):
        prepare_eval(EvalConfig(vla="reactive", ckpt="fine", dynawm=run, out=tmp_path / "o"))


def test_no_vision_dynawm_does_not_render(tmp_path, monkeypatch):
    from dynagrasp_data.sim.env import DynaGraspEnv

    def no_render(self, cam):
        raise AssertionError("rendered although nothing reads pixels")

    monkeypatch.setattr(DynaGraspEnv, "render_camera", no_render)
    save_tiny_dynawm(tmp_path / "nv", variant="no-vision")
    out = run_eval(EvalConfig(vla="reactive", ckpt="fine", tasks=["base-1"], episodes=1, max_steps=20, dynawm=tmp_path / "nv",
                              out=tmp_path / "o"))
    r = out.records[0]
    assert r["arm"] == "dynawm" and r["dynawm_variant"] == "no-vision" and r["steps"] == 20
    assert np.isfinite(r["dynawm_ms"])


@pytest.mark.slow
def test_a_failing_worker_is_reported_not_waited_for(tmp_path):
    (tmp_path / "broken").mkdir()  # exists, so it resolves; loading it fails inside the workers
    (tmp_path / "broken" / "config.json").write_text("{}")
    (tmp_path / "broken" / "model.safetensors").write_bytes(b"")  # looks like a checkpoint, is not one
    cfg = EvalConfig(vla="act", policy_path=str(tmp_path / "broken"), tasks=["base-1"], episodes=2, workers=2,
                     out=tmp_path / "o")
    with pytest.raises(RuntimeError, match=r"an evaluation worker failed \(start-up\)"):
        run_eval(cfg)


def test_resume_identifies_checkpoints_by_hash_not_path(tmp_path):
    import shutil

    save_tiny_dynawm(tmp_path / "a", variant="no-vision")
    shutil.copytree(tmp_path / "a", tmp_path / "moved")
    kw = dict(vla="reactive", ckpt="fine", tasks=["base-1"], max_steps=10, out=tmp_path / "r")
    assert run_eval(EvalConfig(**kw, episodes=1, dynawm=tmp_path / "a")).ran == 1
    assert run_eval(EvalConfig(**kw, episodes=2, dynawm=tmp_path / "moved")).ran == 1
    save_tiny_dynawm(tmp_path / "other", variant="no-vision", seed=1)
    with pytest.raises(ResultsMismatchError, match="dynawm"):
        run_eval(EvalConfig(**kw, episodes=2, dynawm=tmp_path / "other"))


def test_a_dynawm_is_evaluated_under_the_loop_it_was_trained_for_unless_told(tmp_path):
    """The DynaWM's provenance records the latency K of its targets and the M of its closed-loop validation: another
    K or M is refused, naming both; ``allow_loop_mismatch`` runs it and the results record the difference."""
    d = save_tiny_dynawm(tmp_path / "k3")
    (d / "provenance.json").write_text(json.dumps({"recipe": {"latency_steps": 3},
                                                   "loop": {"latency_steps": 3, "n_action_steps": 5}}))
    kw = dict(vla="reactive", tasks=["base-1"], episodes=1, max_steps=8, dynawm=d)
    with pytest.raises(ValueError, match=r"trained for another loop \(latency K: trained 3, now 0\).*--allow-loop"):
        prepare_eval(EvalConfig(**kw, out=tmp_path / "k0"))
    with pytest.raises(ValueError, match=r"executed actions M: trained 5, now 10"):
        prepare_eval(EvalConfig(**kw, latency_steps=3, n_action_steps=10, out=tmp_path / "m10"))
    prepare_eval(EvalConfig(**kw, latency_steps=3, out=tmp_path / "k3"))
    out = run_eval(EvalConfig(**kw, allow_loop_mismatch=True, out=tmp_path / "k0"))
    setting = json.loads((tmp_path / "k0" / "config.json").read_text())["setting"]
    assert setting["loop_mismatch"] == ["latency K: trained 3, now 0"] and out.records
    assert setting["dynawm"]["trained_for"] == {"latency_steps": 3, "n_action_steps": 5}
    # a run's recipe without the field was trained at K = 0
    (d / "provenance.json").write_text(json.dumps({"recipe": {}}))
    with pytest.raises(ValueError, match=r"latency K: trained 0, now 3"):
        prepare_eval(EvalConfig(**kw, latency_steps=3, out=tmp_path / "old"))


def test_one_results_directory_holds_one_split(tmp_path):
    kw = dict(vla="reactive", tasks=["base-1"], episodes=1, max_steps=6, out=tmp_path / "r")
    run_eval(EvalConfig(**kw, split="val"))
    with pytest.raises(ResultsMismatchError, match="split: there 'val', now 'dev'"):
        run_eval(EvalConfig(**kw))
    assert [r["split"] for r in records(tmp_path / "r")] == ["val"]


@pytest.mark.parametrize("vla", ["reactive", "expert", "random"])
def test_episodes_in_lockstep_give_the_serial_records(tmp_path, vla):
    """E episodes stepped side by side in one process (and in two worker processes) give the records of the
    serial loop, field for field but the timings, for the bases that run no network."""
    kw = dict(vla=vla, tasks=["base-1", "speed-2"], episodes=3, max_steps=70)
    serial = run_eval(EvalConfig(**kw, envs_per_worker=1, out=tmp_path / "serial"))
    assert len({r["steps"] for r in serial.records}) > 1 or vla != "reactive"  # the episodes end at different steps
    for e, workers in ((4, 1), (3, 2)):
        vec = run_eval(EvalConfig(**kw, envs_per_worker=e, workers=workers, out=tmp_path / f"e{e}w{workers}"))
        assert [comparable(r) for r in vec.records] == [comparable(r) for r in serial.records]


def test_lockstep_with_dynawm_and_latency_gives_the_serial_records_in_both_arms(tmp_path, tiny_dynawm):
    kw = dict(vla="reactive", tasks=["base-2", "speed-1"], episodes=3, max_steps=40, dynawm=tiny_dynawm,
              also_base=True, latency_steps=2)
    serial = run_eval(EvalConfig(**kw, envs_per_worker=1, out=tmp_path / "serial"))
    vec = run_eval(EvalConfig(**kw, envs_per_worker=5, out=tmp_path / "vec"))
    assert [comparable(r) for r in vec.records] == [comparable(r) for r in serial.records]
    assert {r["arm"] for r in vec.records} == {"base", "dynawm"}
    with pytest.raises(ValueError, match="--envs-per-worker must be >= 1"):
        EvalConfig(**kw, envs_per_worker=0)


def _torchrun(args, nproc=2, env=None):
    import subprocess
    import sys

    from tests.helpers import free_port

    cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc-per-node={nproc}", "--master-addr=127.0.0.1",
           f"--master-port={free_port()}", "-m", "cli.main", "eval", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=Path(__file__).parents[2],
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


@pytest.mark.slow
def test_a_torchrun_sharded_eval_merges_to_the_one_process_records(tmp_path, tiny_dynawm):
    """Two ranks take disjoint (task, seed) units and write their parts; rank 0 merges them into the episodes and
    summary a one-process run writes (timings aside). A killed run resumes its parts; more ranks than units and a
    part of another setting are refused, exit 2."""
    args = ["--vla", "reactive", "--task", "base-1,speed-2", "--episodes", "2", "--max-steps", "30",
            "--dynawm", str(tiny_dynawm), "--also-base"]
    one = run_eval(EvalConfig(vla="reactive", tasks=["base-1", "speed-2"], episodes=2, max_steps=30, dynawm=tiny_dynawm,
                              also_base=True, out=tmp_path / "one"))
    r = _torchrun([*args, "--out", str(tmp_path / "two")])
    assert r.returncode == 0, r.stderr[-3000:]
    two = records(tmp_path / "two")
    assert [comparable(x) for x in two] == [comparable(x) for x in one.records]
    s1, s2 = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("one", "two"))
    assert s2["arms"]["dynawm"]["overall"] == s1["arms"]["dynawm"]["overall"] and s2["comparison"] == s1["comparison"]
    assert not (tmp_path / "two" / "parts").exists()
    # a part left by a killed run: its episodes are kept, the rest run, the merge equals the one-process run
    (tmp_path / "three" / "parts").mkdir(parents=True)
    r = _torchrun([*args, "--out", str(tmp_path / "three"), "--episodes", "1"])
    assert r.returncode == 0, r.stderr[-3000:]
    kept = records(tmp_path / "three")
    (tmp_path / "three" / "parts").mkdir()
    (tmp_path / "three" / "parts" / "rank-1.jsonl").write_text(json.dumps(two[-1]) + "\n")
    r = _torchrun([*args, "--out", str(tmp_path / "three")])
    assert r.returncode == 0, r.stderr[-3000:]
    assert [comparable(x) for x in records(tmp_path / "three")] == [comparable(x) for x in one.records]
    assert kept and not (tmp_path / "three" / "parts").exists()
    # refusals
    r = _torchrun([*args, "--episodes", "1", "--task", "base-1", "--out", str(tmp_path / "few")], nproc=2)
    assert r.returncode != 0 and "2 ranks for 1 (task, seed) units" in r.stdout + r.stderr
    assert not (tmp_path / "few").exists()
    (tmp_path / "four" / "parts").mkdir(parents=True)
    (tmp_path / "four" / "parts" / "rank-0.jsonl").write_text(json.dumps({**two[0], "latency_steps": 3}) + "\n")
    r = _torchrun([*args, "--out", str(tmp_path / "four")])
    assert r.returncode != 0 and "holds episodes of another setting (latency_steps" in r.stdout + r.stderr
    assert "Traceback" not in r.stdout


def test_more_ranks_than_units_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "3")
    monkeypatch.setenv("RANK", "0")
    with pytest.raises(ValueError, match=r"3 ranks for 2 \(task, seed\) units"):
        run_eval(EvalConfig(vla="reactive", tasks=["base-1"], episodes=2, max_steps=5, out=tmp_path / "o"))
    assert not (tmp_path / "o").exists()


def test_a_second_eval_into_a_results_directory_being_written_is_refused(tmp_path):
    from dynagrasp_data.files import BusyError, writer_lock

    out = tmp_path / "r"
    with writer_lock(tmp_path / ".r.eval.lock", "held"):  # what a running eval holds
        with pytest.raises(BusyError, match=f"another dynagrasp eval is writing to {out}"):
            run_eval(EvalConfig(vla="reactive", tasks=["base-1"], episodes=1, max_steps=5, out=out))
    assert not out.exists()
    assert run_eval(EvalConfig(vla="reactive", tasks=["base-1"], episodes=1, max_steps=5, out=out)).records


def test_lockstep_over_many_tasks_reuses_and_closes_environments(tmp_path):
    """More tasks than slots, episodes ending out of order: environments are taken and given back per task and the
    free ones beyond the slots are closed; the records equal the serial run's."""
    kw = dict(vla="reactive", tasks=["base-1", "base-2", "speed-1", "speed-2", "speed-3"], episodes=2, max_steps=25)
    serial = run_eval(EvalConfig(**kw, envs_per_worker=1, out=tmp_path / "serial"))
    vec = run_eval(EvalConfig(**kw, envs_per_worker=3, out=tmp_path / "vec"))
    assert [comparable(r) for r in vec.records] == [comparable(r) for r in serial.records]


def test_the_parts_of_a_killed_sharded_run_are_resumed_and_merged_by_one_process(tmp_path):
    kw = dict(vla="reactive", tasks=["base-1", "speed-2"], episodes=2, max_steps=30)
    ref = run_eval(EvalConfig(**kw, envs_per_worker=1, out=tmp_path / "ref"))
    out = tmp_path / "killed"
    (out / "parts").mkdir(parents=True)
    (out / "parts" / "rank-1.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ref.records[1::2]))
    again = run_eval(EvalConfig(**kw, out=out))
    assert again.ran == len(ref.records) // 2 and not (out / "parts").exists()  # the parts' half is kept
    assert [comparable(r) for r in records(out)] == [comparable(r) for r in ref.records]
