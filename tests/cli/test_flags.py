"""The CLI and the config dataclasses it fills agree: one flag per field, the same defaults, and the fields without a
flag are the ones each config declares internal (``INTERNAL``)."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from cli.main import app

#: command -> (config class path, {CLI parameter: config field} where the names differ, fields the CLI derives)
COMMANDS = {
    "train": ("dynagrasp_data.model.train:TrainConfig", {"task": "tasks"}, ()),
    "collect": ("dynagrasp_data.collect.runner:CollectConfig", {"task": "tasks", "commit_every": "commit_every_s"},
                ("recovery",)),
    "cache-chunks": ("dynagrasp_data.cache.job:CacheConfig", {"task": "tasks", "checkpoints": "checkpoint_root"}, ()),
    "cache-frames": ("dynagrasp_data.stores.frames:FramesConfig", {"task": "tasks"}, ()),
    "finetune-base": ("dynagrasp_data.cache.finetune:FinetuneConfig",
                      {"task": "tasks", "imagenet": "imagenet_backbone"}, ()),
    "eval": ("dynagrasp_data.eval.job:EvalConfig", {"task": "tasks", "checkpoints": "checkpoint_root"}, ()),
}
#: fields whose CLI default is "unset" (None) and the library's the resolved value
UNSET = {("cache-chunks", "rows_per_shard")}


def _config(path: str):
    import importlib

    mod, name = path.split(":")
    return getattr(importlib.import_module(mod), name)


def _command(name: str):
    for c in app.registered_commands:
        if (c.name or c.callback.__name__.replace("_", "-")) == name:
            return c.callback
    raise KeyError(name)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_field_has_its_flag_with_the_same_default(command):
    path, renamed, derived = COMMANDS[command]
    cfg = _config(path)
    params = {renamed.get(p.name, p.name): getattr(p.default, "default", p.default)
              for p in inspect.signature(_command(command)).parameters.values()}
    internal = set(getattr(cfg, "INTERNAL", ()))
    fields = dataclasses.fields(cfg)
    missing = [f.name for f in fields if f.name not in params and f.name not in internal and f.name not in derived]
    assert not missing, f"{command}: fields with no flag that {cfg.__name__}.INTERNAL does not name: {missing}"
    assert not internal & set(params), f"{command}: fields declared internal but given a flag: {internal & set(params)}"
    for f in fields:
        if f.name not in params or (command, f.name) in UNSET:
            continue
        if f.default is not dataclasses.MISSING:
            want = f.default
        elif f.default_factory is not dataclasses.MISSING:
            want = f.default_factory()
        else:
            continue  # required in the config: the CLI gives its own default (e.g. --ckpt coarse)
        have = params[f.name]
        if have is ... or (want == [] and have in ("all", None)):
            continue  # a required flag, or a task selector whose default selects every task
        assert have == want or (have is None and want is None), f"{command} --{f.name}: CLI {have!r}, config {want!r}"


def _script_calls(text: str) -> list[tuple[str, list[str]]]:
    """The ``dynagrasp COMMAND --flag ...`` calls of a shell script: through ``dynagrasp``, ``$dg`` or ``dg``, and
    through one-line wrapper functions (``evalb() { dg eval ... "$@"; }`` makes ``evalb --out`` an ``eval`` call),
    with bash arrays expanded (``setting=(--resize 64)`` then ``dg finetune-base "${setting[@]}"``) and flags held in
    a variable (``r=--resume`` then ``dg train ${r:+"$r"}``)."""
    import re

    text = re.sub(r"\\\n", " ", text)  # one logical line per continued command
    arrays: dict[str, str] = {}  # bash arrays: flags=(--a 1 --b); one set in two branches passes either's words
    for name, words in re.findall(r"(?m)^\s*(\w+)=\(([^)]*)\)", text):
        arrays[name] = f"{arrays.get(name, '')} {words}"
    for name, words in arrays.items():
        text = re.sub(rf'"?\$\{{{name}\[@\]\}}"?', lambda _, w=words: w, text)
    for name, flag in re.findall(r"(?:^|[\s;])(\w+)=(--[a-z][a-z0-9-]*)", text):  # resume=--resume, ${resume:+..}
        text = re.sub(rf'\$\{{{name}:\+"?\${name}"?\}}', flag, text)
    lines = text.splitlines()
    call = re.compile(r"(?:^|[\s;{(&|])(?:\S*/)?(?:dynagrasp|\$dg|dg)\s+([a-z][a-z-]*)((?:\s+[^;&|]*)?)")
    wrappers = {}
    for line in lines:
        m = re.match(r"\s*([A-Za-z_]\w*)\(\)\s*\{(.*)\}", line)
        if m and m.group(1) != "dg":
            inner = call.search(m.group(2))
            if inner:
                wrappers[m.group(1)] = inner.group(1)
    calls = []
    for line in lines:
        code = line.split(" #")[0]
        if code.lstrip().startswith(("#", "echo", "stage")) or re.match(r"\s*dg\(\)", code):
            continue
        for m in call.finditer(code):
            calls.append((m.group(1), re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", m.group(2))))
        for name, cmd in wrappers.items():
            for m in re.finditer(rf"(?:^|[\s;&|]){name}\s+([^;&|]*)", code):
                if not re.match(rf"\s*{name}\(\)", code):
                    calls.append((cmd, re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", m.group(1))))
    return calls


def test_script_calls_are_parsed_through_wrappers():
    text = ('dg() { nice .venv/bin/dynagrasp "$@"; }\nevalb() { dg eval --vla x \\\n  --task y "$@"; }\n'
            'evalb --out a --latency-steps 3\n$dg collect --task t --root "$W/data"  # --not-a-flag\n'
            'echo "dynagrasp demo --x"\nset=(--size 128 --workers 2)\nr=""; [ -f x ] && r=--overwrite\n'
            'dg cache-frames "${set[@]}" --out o ${r:+"$r"}\n')
    assert sorted(_script_calls(text)) == [("cache-frames", ["--size", "--workers", "--out", "--overwrite"]),
                                           ("collect", ["--task", "--root"]), ("eval", ["--out", "--latency-steps"]),
                                           ("eval", ["--vla", "--task"])]


@pytest.mark.parametrize("script", ["demo.sh", "measured.sh", "benchmark.sh"])
def test_the_scripts_call_commands_and_flags_that_exist(script):
    """The README's chains (``scripts/*.sh``) run hours before a renamed flag would stop them: every command they call
    exists and every flag they pass is one of its options."""
    from pathlib import Path

    import typer

    group = typer.main.get_command(app)
    calls = _script_calls((Path(__file__).parents[2] / "scripts" / script).read_text())
    assert calls, f"{script}: no dynagrasp call found"
    for cmd, flags in calls:
        assert cmd in group.commands, f"{script}: `dynagrasp {cmd}` is not a command"
        opts = {o for p in group.commands[cmd].params for o in (*p.opts, *p.secondary_opts)}
        unknown = [f for f in flags if f not in opts]
        assert not unknown, f"{script}: `dynagrasp {cmd}` has no option {unknown}"
