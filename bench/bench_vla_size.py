"""The paper's VLAs at their published sizes, offline: what ``cache-chunks`` and ``eval`` cost per chunk on this machine.

For each of ``--vlas`` it builds a lerobot checkpoint of the published architecture with random weights on
DynaGrasp's features (three 256 px cameras, 9-D state, 7-D action, 10-action chunks), with no Hub access:

  smolvla  SmolVLAConfig's defaults (lerobot's smolvla_base settings: the first 16 of the VLM's 32 layers, an
           expert 0.75 as wide, cross-attention every other layer, 512 px inputs, 10 flow steps) on a local
           SmolVLM2-500M-Video-Instruct stand-in of the published dimensions
           (:func:`dynagrasp_data.testing.published_vlm.write_published_smolvlm`: config, word-level tokenizer padded
           to the published vocabulary, processor)
  xvla     XVLAConfig's defaults (24-layer 1024-wide action transformer) on Florence-2-large's DaViT + BART
           dimensions (:data:`XVLA_FLORENCE`), ``action_mode="auto"`` (7-D), a local word-level tokenizer padded to
           Florence-2's vocabulary in place of facebook/bart-large
  pi0      PI0Config's defaults (PaliGemma gemma_2b + gemma_300m expert, 224 px); lerobot's build also holds the
           output layers of both Gemmas, which inference never uses, so it counts more than the published size
  pi05     PI05Config's defaults (the same sizes)

saves it with lerobot's pre/post-processors (normalisation statistics of the dataset), and runs the real commands
on it, each in its own process:

  dynagrasp cache-chunks --vla V --policy-path CKPT --root R --task T  (every --frame-step-th frame of the episode)
  dynagrasp eval --vla V --policy-path CKPT --task T --episodes 1 --workers 1 --max-steps S

The commands run under a thin wrapper (this script's ``--_child cli`` mode) that times every forward pass of the
base policy (``LeRobotPolicy.chunk_batch``) and records the process's peak resident memory, then calls the CLI
unchanged. Printed per VLA: parameter count, checkpoint size on disk, and for the build and each command its wall
time (imports, checkpoint load and the run), peak resident memory, forward passes, and the median seconds per pass
and per chunk (a cache pass computes ``--batch-size`` chunks, an eval pass one), in wall time and in CPU time of all
the process's threads (the figure that other jobs on the machine inflate least).

Each VLA's parameters are first counted on PyTorch's meta device (nothing allocated). It runs only where its
estimated peak memory (twice its float32 weights, as a checkpoint load briefly holds the initialised model and the
loaded tensors, plus ``--overhead-gib``) fits in the memory available when the script starts; otherwise the script
prints the estimate instead. ``--no-run`` prints only the counts and estimates. The weights are random: the actions, and the
episode's outcome, mean nothing; the cost is the architecture's.

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 .venv/bin/python bench/bench_vla_size.py                 # SmolVLA
    .venv/bin/python bench/bench_vla_size.py --vlas smolvla,xvla,pi0,pi05 --max-steps 25
    .venv/bin/python bench/bench_vla_size.py --vlas xvla,pi0,pi05 --no-run                 # sizes only
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
VLAS = ("smolvla", "xvla", "pi0", "pi05")
H = 10  # the chunk length dynagrasp caches and evaluates
#: Florence-2-large (DaViT vision tower + BART text model), the backbone of the published X-VLA, in transformers'
#: native Florence2Config format
XVLA_FLORENCE = {
    "vision_config": {
        "depths": [1, 1, 9, 1], "patch_size": [7, 3, 3, 3], "patch_stride": [4, 2, 2, 2],
        "patch_padding": [3, 1, 1, 1], "patch_prenorm": [False, True, True, True], "embed_dim": [256, 512, 1024, 2048],
        "num_heads": [8, 16, 32, 64], "num_groups": [8, 16, 32, 64], "window_size": 12, "projection_dim": 1024,
        "max_temporal_embeddings": 100, "max_position_embeddings": 50,
    },
    "text_config": {
        "model_type": "bart", "vocab_size": 51289, "d_model": 1024, "encoder_layers": 12, "decoder_layers": 12,
        "encoder_attention_heads": 16, "decoder_attention_heads": 16, "encoder_ffn_dim": 4096,
        "decoder_ffn_dim": 4096, "max_position_embeddings": 4096,
    },
    "projection_dim": 1024,
}


def gib(n_bytes: float) -> float:
    return n_bytes / 2**30


def peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # kB on Linux


def available_bytes() -> int:
    """MemAvailable of /proc/meminfo: what this machine can give a new process without swapping."""
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no MemAvailable in /proc/meminfo")


def dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


# ------------------------------------------------------------------------------------------------ building
def _features() -> dict:
    from lerobot.configs.types import FeatureType, PolicyFeature

    from dynagrasp_data.features import ACTION, CAMERAS, IMAGE_SIZE, OBS_IMAGES, OBS_STATE, STATE_DIM

    inputs = {OBS_IMAGES[c]: PolicyFeature(FeatureType.VISUAL, (3, IMAGE_SIZE, IMAGE_SIZE)) for c in CAMERAS}
    inputs[OBS_STATE] = PolicyFeature(FeatureType.STATE, (STATE_DIM,))
    return {"input_features": inputs, "output_features": {ACTION: PolicyFeature(FeatureType.ACTION, (7,))}}


def _config(kind: str, work: Path):
    """The lerobot config of ``kind`` at its published size on DynaGrasp's features (local files under ``work``)."""
    common = {**_features(), "chunk_size": H, "n_action_steps": H, "device": "cpu"}
    if kind == "smolvla":
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

        from dynagrasp_data.testing.published_vlm import write_published_smolvlm

        vlm = write_published_smolvlm(work / "smolvlm2-500m-video-instruct")
        return SmolVLAConfig(**common, vlm_model_name=str(vlm), load_vlm_weights=False)
    if kind == "xvla":
        from lerobot.policies.xvla.configuration_xvla import XVLAConfig
        from transformers import AutoTokenizer

        from dynagrasp_data.testing.tiny_vlm import write_tokenizer

        vocab = XVLA_FLORENCE["text_config"]["vocab_size"]
        path = write_tokenizer(work / "bart-tokenizer", vocab_size=vocab, pad="<pad>", bos="<s>", eos="</s>")
        tok = AutoTokenizer.from_pretrained(path)
        ids = {"pad_token_id": tok.pad_token_id, "bos_token_id": tok.bos_token_id, "eos_token_id": tok.eos_token_id}
        florence = {**XVLA_FLORENCE, "text_config": {**XVLA_FLORENCE["text_config"], **ids}}
        return XVLAConfig(**common, florence_config=florence, tokenizer_name=str(path), action_mode="auto")
    if kind in ("pi0", "pi05"):
        if kind == "pi0":
            from lerobot.policies.pi0.configuration_pi0 import PI0Config as Config
        else:
            from lerobot.policies.pi05.configuration_pi05 import PI05Config as Config
        return Config(**common)
    raise ValueError(f"unknown VLA {kind!r}; choose from {', '.join(VLAS)}")


def _model_class(kind: str):
    """The class whose parameters are the policy's: the policy itself, or for pi0/pi0.5 the model inside it (their
    policy constructor moves the model to ``config.device``, which a meta-device build cannot)."""
    if kind == "pi0":
        from lerobot.policies.pi0.modeling_pi0 import PI0Pytorch

        return PI0Pytorch
    if kind == "pi05":
        from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch

        return PI05Pytorch
    from lerobot.policies.factory import get_policy_class

    return get_policy_class(kind)


def count_params(kind: str, work: Path) -> int:
    """Parameters of ``kind`` at its published size, built on the meta device (no memory allocated)."""
    import torch

    cfg = _config(kind, work)
    with torch.device("meta"):
        model = _model_class(kind)(cfg)
    return sum(p.numel() for p in model.parameters())


def build_checkpoint(kind: str, work: Path, dataset: Path) -> dict:
    """Build ``kind`` with random weights, save it with its processors to ``work/<kind>/pretrained_model``."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from dynagrasp_data.datasets import repo_id

    t0 = time.perf_counter()
    cfg = _config(kind, work)
    torch.manual_seed(0)
    policy = get_policy_class(kind)(cfg)
    params = sum(p.numel() for p in policy.parameters())
    stats = LeRobotDatasetMetadata(repo_id(dataset.name), root=dataset).stats
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    out = work / kind / "pretrained_model"
    for obj in (policy, pre, post):
        obj.save_pretrained(out)
    return {"params": params, "path": str(out), "disk_bytes": dir_bytes(out), "seconds": time.perf_counter() - t0,
            "peak_rss_bytes": peak_rss_bytes()}


# ------------------------------------------------------------------------------------------------ children
def _child_cli(log: Path, argv: list[str]) -> None:
    """``dynagrasp <argv>`` in this process, with every ``LeRobotPolicy.chunk_batch`` call timed; the timings, the
    exit code and the peak resident memory go to ``log`` (JSON) however the command ends."""
    from dynagrasp_data.policies.lerobot import LeRobotPolicy

    calls: list[tuple[float, float, int]] = []  # (wall s, CPU s of all threads, chunks) per forward pass
    inner = LeRobotPolicy.chunk_batch

    def timed(self, batch, seed=None, noise=None):
        t0, c0 = time.perf_counter(), time.process_time()
        out = inner(self, batch, seed=seed, noise=noise)
        calls.append((time.perf_counter() - t0, time.process_time() - c0, len(out)))
        print(f"[bench] forward pass {len(calls)}: {len(out)} chunks in {calls[-1][0]:.2f} s "
              f"({calls[-1][1]:.2f} CPU s)", file=sys.stderr, flush=True)
        return out

    LeRobotPolicy.chunk_batch = timed
    from cli.main import app

    code = 0
    try:
        app(args=argv, prog_name="dynagrasp")
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        log.write_text(json.dumps({"calls": calls, "code": code, "peak_rss_bytes": peak_rss_bytes()}))
    raise SystemExit(code)


def _child(argv: list[str]) -> None:
    mode, log, *rest = argv
    if mode == "cli":
        _child_cli(Path(log), rest)
    elif mode == "build":
        kind, work, dataset = rest
        Path(log).write_text(json.dumps(build_checkpoint(kind, Path(work), Path(dataset))))
    elif mode == "count":
        kind, work = rest
        Path(log).write_text(json.dumps({"params": count_params(kind, Path(work))}))
    else:
        raise SystemExit(f"unknown child mode {mode!r}")


def run_child(mode: str, args: list[str], work: Path, name: str) -> dict:
    """This script's ``--_child mode`` in a fresh process (output to ``work/<name>.log``); its JSON record with the
    wall time added. A failure stops the bench with the log's last lines."""
    log, out = work / f"{name}.json", work / f"{name}.log"
    log.unlink(missing_ok=True)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", mode, str(log), *args]
    t0 = time.perf_counter()
    env = {**os.environ, "COLUMNS": "200"}  # one summary line, not wrapped at a pipe's default width
    with open(out, "w") as f:
        rc = subprocess.run(cmd, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    wall = time.perf_counter() - t0
    tail = "\n".join(out.read_text(errors="replace").strip().splitlines()[-15:])
    if rc != 0 or not log.is_file():
        raise SystemExit(f"{name} failed (exit {rc}); the end of {out}:\n{tail}")
    record = json.loads(log.read_text())
    record.update(wall=wall, last_line=tail.splitlines()[-1] if tail else "")
    return record


# ------------------------------------------------------------------------------------------------ the bench
def _pass_stats(record: dict) -> tuple[int, int, float | None, float | None, float | None]:
    """(passes, chunks, median wall s per pass, median wall s per chunk, median CPU s per chunk)."""
    calls = record.get("calls", [])
    if not calls:
        return 0, 0, None, None, None
    per_pass = statistics.median(s for s, _, _ in calls)
    per_chunk = statistics.median(s / n for s, _, n in calls)
    cpu_per_chunk = statistics.median(c / n for _, c, n in calls)
    return len(calls), sum(n for _, _, n in calls), per_pass, per_chunk, cpu_per_chunk


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def bench_one(kind: str, args, work: Path, dataset: Path) -> list[str]:
    """Build ``kind``, run the two commands on it; the table rows."""
    built = run_child("build", [kind, str(work), str(dataset)], work, f"{kind}-build")
    ckpt = built["path"]
    print(f"{kind}: {built['params'] / 1e6:.1f} M parameters, checkpoint {gib(built['disk_bytes']):.2f} GiB on disk "
          f"({ckpt}), built and saved in {built['wall']:.0f} s", flush=True)
    cache = run_child("cli", [
        "cache-chunks", "--vla", kind, "--policy-path", ckpt, "--root", str(dataset.parent), "--task", args.task,
        "--out", str(work / "caches" / f"{kind}.zarr"), "--batch-size", str(args.batch_size),
        "--frame-step", str(args.frame_step), "--overwrite"], work, f"{kind}-cache-chunks")
    print(f"  cache-chunks: {cache['wall']:.0f} s; {cache['last_line']}", flush=True)
    ev = run_child("cli", [
        "eval", "--vla", kind, "--policy-path", ckpt, "--task", args.task, "--episodes", "1", "--workers", "1",
        "--envs-per-worker", "1", "--max-steps", str(args.max_steps), "--torch-threads", str(args.torch_threads),
        "--out", str(work / "eval" / kind), "--overwrite"], work, f"{kind}-eval")
    print(f"  eval: {ev['wall']:.0f} s; {ev['last_line']}", flush=True)
    rows = [f"| {kind} | build + save | {built['params'] / 1e6:.1f} M | {gib(built['disk_bytes']):.2f} | "
            f"{built['wall']:.0f} | {gib(built['peak_rss_bytes']):.2f} | - | - | - | - | - |"]
    for name, rec in (("cache-chunks", cache), ("eval", ev)):
        passes, chunks, per_pass, per_chunk, cpu_per_chunk = _pass_stats(rec)
        rows.append(f"| {kind} | {name} | | | {rec['wall']:.0f} | {gib(rec['peak_rss_bytes']):.2f} | {passes} | "
                    f"{chunks} | {_fmt(per_pass, '.2f')} | {_fmt(per_chunk, '.2f')} | {_fmt(cpu_per_chunk, '.2f')} |")
    return rows


def main() -> None:
    if sys.argv[1:2] == ["--_child"]:
        _child(sys.argv[2:])
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vlas", default="smolvla", help=f"comma-separated, of {', '.join(VLAS)}")
    ap.add_argument("--task", default="base-1")
    ap.add_argument("--root", type=Path, default=None,
                    help="dataset root holding --task (default: collect one episode into the work folder)")
    ap.add_argument("--work", type=Path, default=None, help="folder for checkpoints, caches, logs (default: a temp dir)")
    ap.add_argument("--batch-size", type=int, default=16, help="cache-chunks --batch-size")
    ap.add_argument("--frame-step", type=int, default=1, help="cache-chunks --frame-step")
    ap.add_argument("--max-steps", type=int, default=50, help="eval --max-steps (M = 5 actions per chunk)")
    ap.add_argument("--torch-threads", type=int, default=os.cpu_count() or 1, help="eval --torch-threads")
    ap.add_argument("--overhead-gib", type=float, default=3.0,
                    help="memory a run needs besides twice the float32 weights (libraries, activations, the sim)")
    ap.add_argument("--no-run", action="store_true", help="only count parameters and estimate memory")
    args = ap.parse_args()
    kinds = [k.strip() for k in args.vlas.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in VLAS]
    if unknown or not kinds:
        ap.error(f"--vlas: unknown {', '.join(unknown) or '(none given)'}; choose from {', '.join(VLAS)}")
    for name in ("batch_size", "frame_step", "max_steps", "torch_threads"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.root is not None and not (args.root / args.task / "meta" / "info.json").is_file():
        ap.error(f"--root {args.root} holds no dataset {args.task!r} (no {args.task}/meta/info.json)")

    work = Path(args.work or tempfile.mkdtemp(prefix="bench-vla-size-")).resolve()
    work.mkdir(parents=True, exist_ok=True)
    avail = available_bytes()
    print(f"work folder {work}; {gib(avail):.1f} GiB available; {os.cpu_count()} CPUs", flush=True)
    dataset = None
    rows = []
    for kind in kinds:
        params = run_child("count", [kind, str(work)], work, f"{kind}-count")["params"]
        need = 2 * 4 * params + args.overhead_gib * 2**30
        estimate = (f"{kind}: {params / 1e6:.1f} M parameters: {gib(4 * params):.1f} GiB of float32 weights "
                    f"({gib(2 * params):.1f} GiB in bfloat16); a run needs about {gib(need):.1f} GiB")
        if args.no_run or need > avail:
            why = "--no-run" if args.no_run else f"more than the {gib(avail):.1f} GiB available: not run"
            print(f"{estimate}; {why}", flush=True)
            rows.append(f"| {kind} | not run (estimate) | {params / 1e6:.1f} M | ~{gib(4 * params):.2f} | - | "
                        f"~{gib(need):.1f} | - | - | - | - | - |")
            continue
        print(f"{estimate}: running", flush=True)
        if dataset is None:
            root = args.root
            if root is None:
                root = work / "data"
                rec = run_child("cli", ["collect", "--task", args.task, "--episodes", "1", "--root", str(root)],
                                work, "collect")
                print(f"collected one {args.task} episode in {rec['wall']:.0f} s", flush=True)
            dataset = (root / args.task).resolve()
        rows += bench_one(kind, args, work, dataset)

    print(f"\n{args.task}, one episode: cache-chunks --frame-step {args.frame_step} --batch-size {args.batch_size}; "
          f"eval --max-steps {args.max_steps} --torch-threads {args.torch_threads}; CPU, float32, random weights")
    print("| VLA | step | parameters | disk GiB | wall s | peak RSS GiB | passes | chunks | s/pass (median) | "
          "s/chunk (median) | CPU s/chunk (median) |\n| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
          "| ---: |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
