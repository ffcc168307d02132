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
    "cache-frames": ("dynagrasp_data.cache.frames:FramesConfig", {"task": "tasks"}, ()),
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
