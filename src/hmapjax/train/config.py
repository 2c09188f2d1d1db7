"""Run configs: `file.py:arg` config files, `--config.key=value` overrides, the loop's defaults.

A config file (big_vision style) defines `get_config(arg) -> ml_collections.ConfigDict`,
usually starting from `default_config()` below and setting `task` and the task's own
sub-config; its docstring says how to run it and what it should show.

    config = load_config("experiments/toy.py:small", ["--config.steps=200"])
"""

from __future__ import annotations

import ast
import difflib
import importlib.util
import inspect
import json
import sys
from pathlib import Path

import ml_collections

__all__ = ["ConfigError", "default_config", "load_config", "load_config_file",
           "apply_overrides", "to_flat_dict", "config_diff", "RESUME_SAFE_KEYS"]


class ConfigError(ValueError):
    """A config that cannot be loaded or run: bad file, unknown arg or key, bad value,
    a workdir holding another config's run."""


def warmup_cosine(c, learning_rate: float, warmup_steps: int,
                  final_lr_fraction: float = 0.05) -> None:
    """Set c.optimizer's schedule: a linear warm-up over warmup_steps to learning_rate,
    then a cosine to final_lr_fraction of it at c.steps."""
    c.optimizer.learning_rate = learning_rate
    c.optimizer.schedule = "warmup_cosine"
    c.optimizer.warmup_steps = warmup_steps
    c.optimizer.final_lr_fraction = final_lr_fraction


def choose_arg(arg, args, default: str) -> str:
    """A config file's `get_config(arg)` argument: `default` when None or empty, else one
    of `args`, or a ConfigError (a ValueError) listing them."""
    arg = arg or default
    if arg not in args:
        raise ConfigError(f"unknown arg {arg!r}; choose one of {', '.join(args)}")
    return arg


def default_config() -> ml_collections.ConfigDict:
    """Every key the train loop reads, with its default. Config files start from this."""
    c = ml_collections.ConfigDict()
    c.task = ""              # a name in train.tasks.TASKS
    c.seed = 0               # model init and the data/step keys derive from it (steps.py)
    c.steps = 1000           # total optimizer steps (a resumed run continues to this)
    c.batch_size = 32        # global batch; must be divisible by the device count
    c.optimizer = ml_collections.ConfigDict()
    c.optimizer.name = "adam"            # adam | adamw | sgd
    c.optimizer.learning_rate = 1e-3     # peak learning rate (an array in opt_state)
    c.optimizer.weight_decay = 0.0       # adamw: decoupled; sgd: L2 added to the grads
    c.optimizer.momentum = 0.9           # sgd only (0 = plain SGD)
    c.optimizer.b1 = 0.9                 # adam / adamw
    c.optimizer.b2 = 0.999
    c.optimizer.eps = 1e-8
    c.optimizer.clip_norm = 0.0          # clip grads to this global norm; 0 = off
    c.optimizer.schedule = "constant"    # constant | warmup_cosine (multiplies the lr)
    c.optimizer.warmup_steps = 0         # linear warm-up from 0 (warmup_cosine)
    c.optimizer.final_lr_fraction = 0.0  # cosine ends at this fraction of the peak
    c.log_every = 50         # JSON line to workdir/log.jsonl (means over the interval)
    c.eval_every = 0         # task.evaluate every this many steps; 0 = only at checkpoints
    c.ckpt_every = 500       # checkpoint every this many steps (and at the last step)
    c.keep = 3               # keep the latest `keep` checkpoints (+ the best, see below)
    c.best_metric = ""       # a key of task.evaluate's dict to keep the best checkpoint by
    c.best_mode = "min"      # min | max
    c.max_skipped = 10       # stop when this many consecutive steps had a non-finite loss
    c.distributed = False    # jax.distributed.initialize() first (multi-host)
    c.progress = True        # tqdm bar on stderr
    c.tensorboard = True     # also write the logged scalars to a TensorBoard event file in
    #                          the workdir (needs tensorboardX: pip install 'hmapjax[tb]')
    return c


# keys that may change between a run and its resumption (they do not change the numbers
# of the steps both runs make); every other key must match the saved config.json.
def legacy_values() -> dict:
    """Keys added after runs were saved, with the value such a run had: a saved config
    without the key compares as that value (a CorrNet run from before corrnet.pool trained
    on the default pool, pipeline.hypotheses.PoolSpec.of_run), so it still resumes. (A
    function: the pool's owner imports JAX, which this module does not.)"""
    from hmapjax.pipeline.hypotheses import PoolSpec

    return {f"corrnet.pool.{k}": v for k, v in PoolSpec().as_dict().items()}

RESUME_SAFE_KEYS = ("steps", "log_every", "eval_every", "ckpt_every", "keep", "max_skipped",
                    "distributed", "progress", "tensorboard")


def load_config_file(spec: str) -> ml_collections.ConfigDict:
    """`path/to/file.py[:arg]` -> the file's `get_config(arg)` (arg None when omitted).

    The path ends at the first `.py:` (or is the whole spec), so a path may hold a colon
    and the arg is everything after it, spaces and colons included: a shell passes
    "experiments/corrnet.py:CorrNet w/o CC" (quoted) as one argument."""
    path_s, sep, arg = spec.partition(".py:")
    path_s = path_s + ".py" if sep else spec
    path = Path(path_s)
    if not path_s.endswith(".py"):
        raise ConfigError(f"config {spec!r}: expected path/to/file.py[:arg]")
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    name = f"_hmapjax_config_{abs(hash(str(path.resolve())))}"
    mod_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(mod_spec)
    sys.modules[name] = module  # dataclasses etc. in the file look their module up
    try:
        mod_spec.loader.exec_module(module)
    except Exception as e:
        raise ConfigError(f"config file {path} failed to import: {type(e).__name__}: {e}") from e
    finally:
        sys.modules.pop(name, None)
    get_config = getattr(module, "get_config", None)
    if not callable(get_config):
        raise ConfigError(f"config file {path} defines no get_config(arg)")
    takes_arg = bool(inspect.signature(get_config).parameters)
    if arg and not takes_arg:
        raise ConfigError(f"config file {path}: get_config() takes no arg, got {arg!r}")
    try:
        config = get_config(arg or None) if takes_arg else get_config()
    except (KeyError, ValueError) as e:
        msg = e.args[0] if e.args else e
        raise ConfigError(f"config file {path}: get_config({arg!r}) failed: {msg}") from e
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"config file {path}: get_config({arg!r}) returned "
                          f"{type(config).__name__}, not an ml_collections.ConfigDict")
    return config


def to_flat_dict(config) -> dict:
    """{'optimizer.learning_rate': 0.001, ...}: leaves of a ConfigDict or nested dict,
    normalised through JSON (tuples -> lists) so a saved config compares equal."""
    tree = json.loads(config.to_json()) if hasattr(config, "to_json") else config
    out = {}

    def walk(prefix, node):
        for k, v in node.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict) and v:
                walk(key + ".", v)
            else:
                out[key] = v

    walk("", tree)
    return out


def _parse_value(key: str, text: str, old):
    """`text` as a value of the type of `old` (the value in the config)."""
    def literal():
        try:
            return ast.literal_eval(text)
        except (ValueError, SyntaxError):
            return text  # a bare word: a string

    try:
        if isinstance(old, bool):
            low = text.lower()
            if low in ("true", "1", "yes"):
                return True
            if low in ("false", "0", "no"):
                return False
            raise ValueError
        if isinstance(old, int):
            return int(text)
        if isinstance(old, float):
            return float(text)
        if isinstance(old, str):
            return text
        if isinstance(old, tuple | list):
            value = literal()
            if not isinstance(value, tuple | list):
                value = (value,)
            return type(old)(value)
        return literal()  # None or another type: a Python literal, else a string
    except ValueError:
        raise ConfigError(f"--config.{key}={text}: not a valid {type(old).__name__} "
                          f"(the current value is {old!r})") from None


def apply_overrides(config: ml_collections.ConfigDict, overrides) -> ml_collections.ConfigDict:
    """Apply `--config.a.b=value` strings (or `a.b=value`) to a copy of `config`. The value is
    parsed with the type of the existing one; an unknown key is an error naming the key."""
    config = ml_collections.ConfigDict(config.to_dict())
    known = to_flat_dict(config)
    for item in overrides:
        body = item[2:] if item.startswith("--") else item
        if not body.startswith("config."):
            raise ConfigError(f"unrecognised argument {item!r} (overrides are "
                              f"--config.key=value)")
        key, eq, text = body[len("config."):].partition("=")
        if not eq:
            raise ConfigError(f"override {item!r} has no '=value'")
        node = config
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.get(p) if isinstance(node, ml_collections.ConfigDict) else None
        if not isinstance(node, ml_collections.ConfigDict) or parts[-1] not in node:
            close = difflib.get_close_matches(key, list(known), n=3, cutoff=0.7)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ConfigError(f"unknown config key {key!r}{hint}")
        old = node[parts[-1]]
        if isinstance(old, ml_collections.ConfigDict):
            raise ConfigError(f"config key {key!r} is a group, not a value "
                              f"(set one of {', '.join(k for k in known if k.startswith(key))})")
        value = _parse_value(key, text, old)
        try:
            node[parts[-1]] = value
        except TypeError as e:  # ConfigDict refuses a type change (e.g. None -> other)
            raise ConfigError(f"--config.{key}={text}: {e}") from None
    return config


def load_config(spec: str, overrides=()) -> ml_collections.ConfigDict:
    """The config of `path/file.py:arg` with the overrides applied."""
    return apply_overrides(load_config_file(spec), overrides)


def config_diff(saved: dict, current, ignore=RESUME_SAFE_KEYS) -> list[str]:
    """Flat keys whose values differ between a saved flat config and `current`, as
    'key: saved -> current' strings (keys under `ignore` are skipped)."""
    a = saved
    b = to_flat_dict(current)
    out, legacy = [], legacy_values()
    for k in sorted(set(a) | set(b)):
        if k in ignore:
            continue
        old = a.get(k, legacy.get(k, "<absent>"))
        if old != b.get(k, "<absent>"):
            out.append(f"{k}: {old!r} -> {b.get(k, '<absent>')!r}")
    return out
