"""A training run's folder: the one module that knows its layout (below pipeline/ and train/;
both read runs through it).

    WORKDIR/
      config.json          the resolved run config (train writes it before the first step)
      log.jsonl            one JSON record a line: a TrainRecord every log_every steps, an
                           EvalRecord after each evaluation (train.writer writes them)
      checkpoints/<step>/  the train state of each kept step (ckpt.py, orbax)
      events.out.tfevents.*  the same scalars for TensorBoard, when tensorboardX is there
      params.npz           instead of log and checkpoints/, in an exported run (the zoo's):
                           the parameters and model variables of one step, no optimiser

An exported stage is read like a trained one. When a `manifest.json` one or two folders up
(the zoo's run folder) lists its files with their sha256, every file read is checked
against it first, and a mismatch is a RunError naming the damaged file.

A run folder (`RUN_DIR`, the demo's for instance) holds stage runs one or two levels down;
`find_stages` classifies them by their config's task. `restore_params` rebuilds a stage's
net from its config (the models' own `from_config`) and restores its parameters alone: no
optimiser, nothing of train/. Everything is read, never guessed from folder names: a
missing or malformed file is a RunError (FileNotFoundError when the folder is no run)
naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import re
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any, NamedTuple

from hmapjax import ckpt
from hmapjax.bop.write import atomic_write

__all__ = ["CONFIG", "LOG", "CHECKPOINTS", "RunError", "TrainRecord", "EvalRecord",
           "read_config", "write_config", "read_log", "last_eval", "cut_log", "write_text",
           "latest_step", "find_stages", "Restored", "restore_params", "STAGE_TASKS",
           "PARAMS", "MANIFEST", "export_params", "export_model", "sha256", "check_files",
           "is_stage"]

CONFIG, LOG, CHECKPOINTS = "config.json", "log.jsonl", "checkpoints"
PARAMS, MANIFEST = "params.npz", "manifest.json"
STEP_KEY = "__step__"
"""params.npz's key holding the exported checkpoint step (the others: 'params' / 'rest' +
the leaf's jax keystr path)."""


class RunError(ValueError):
    """A run folder's file is malformed (the message names it)."""


# -- config.json -------------------------------------------------------------------------------

def read_config(workdir) -> dict:
    """The run config of `workdir` (a plain dict, as written)."""
    path = Path(workdir) / CONFIG
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: not a train workdir")
    try:
        cfg = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunError(f"{path} is not valid JSON ({e})") from None
    if not isinstance(cfg, dict):
        raise RunError(f"{path}: expected a JSON object, got {type(cfg).__name__}")
    return cfg


def write_text(path, text: str) -> None:
    """Write `text` to `path` atomically (a temporary file renamed over it): the one writer
    of a run folder's small files."""
    atomic_write(path, lambda f: f.write(text.encode()))


def write_config(workdir, config_json: str) -> None:
    write_text(Path(workdir) / CONFIG, config_json)


# -- log.jsonl ---------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class TrainRecord:
    """A training interval's line: the step it ends at and its scalars (loss and the task's
    metrics as interval means, lr, skipped, skipped_total, steps_per_s; None for a NaN)."""
    step: int
    scalars: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class EvalRecord:
    """An evaluation's line: the step and the task's evaluate() metrics."""
    step: int
    metrics: dict[str, Any]


def _record(line: str, path: Path, n: int) -> TrainRecord | EvalRecord:
    try:
        d = json.loads(line)
    except json.JSONDecodeError as e:
        raise RunError(f"{path}, line {n}: not valid JSON ({e})") from None
    if not isinstance(d, dict) or not isinstance(d.get("step"), int):
        raise RunError(f"{path}, line {n}: a record needs an integer 'step'")
    if "eval" in d:
        return EvalRecord(d["step"], dict(d["eval"]))
    return TrainRecord(d["step"], {k: v for k, v in d.items() if k != "step"})


def read_log(workdir) -> list[TrainRecord | EvalRecord]:
    """The records of workdir/log.jsonl in order ([] when there is no log yet). A last line
    cut short (a process killed while writing it) is dropped; a bad line before it is a
    RunError naming the file and line."""
    path = Path(workdir) / LOG
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            out.append(_record(line, path, n))
        except RunError:
            if n == len(lines) and not path.read_text().endswith("\n"):
                break  # the line being written when the process died
            raise
    return out


def last_eval(workdir) -> dict:
    """The metrics of the last evaluation workdir logged ({} when none)."""
    evals = [r for r in read_log(workdir) if isinstance(r, EvalRecord)]
    return evals[-1].metrics if evals else {}


def cut_log(workdir, step: int) -> None:
    """Drop the log records after `step` (a run resumed from that step's checkpoint logs
    them again), atomically; a last line cut short goes too."""
    path = Path(workdir) / LOG
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("step"), int) and rec["step"] <= step:
            keep.append(line)
    write_text(path, "".join(f"{line}\n" for line in keep))


# -- checkpoints -------------------------------------------------------------------------------

def latest_step(workdir) -> int | None:
    """The newest saved step of the run (None when it has saved none; an exported run's
    step)."""
    workdir = Path(workdir)
    steps = ckpt.saved_steps(workdir / CHECKPOINTS)
    if not steps and (workdir / PARAMS).is_file():
        return _exported_step(workdir)
    return steps[-1] if steps else None


def is_stage(workdir) -> bool:
    """A stage run: config.json with checkpoints/ (trained here) or params.npz (exported)."""
    wd = Path(workdir)
    return (wd / CONFIG).is_file() and ((wd / CHECKPOINTS).is_dir() or (wd / PARAMS).is_file())


# -- exported runs (params.npz) and their manifest's hashes ------------------------------------

def sha256(path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _manifest_of(workdir: Path, root=None) -> tuple[Path, dict] | None:
    """The manifest.json one or two folders above workdir (in `root` when given), with its
    folder."""
    places = (workdir.parent, workdir.parent.parent) if root is None else (Path(root),)
    for folder in places:
        path = folder / MANIFEST
        if path.is_file():
            try:
                m = json.loads(path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise RunError(f"{path} is not valid JSON ({e})") from None
            if not isinstance(m, dict) or not isinstance(m.get("files"), dict):
                raise RunError(f"{path}: a manifest needs a 'files' object "
                               f"{{relative path: sha256}}")
            return folder, m
    return None


def check_files(workdir, names=(CONFIG, PARAMS), root=None) -> None:
    """Check workdir's files against the sha256 of the manifest one or two folders above
    it (in `root` when given; nothing to check without one). RunError naming the file when
    it is damaged, missing or unlisted."""
    workdir = Path(workdir)
    found = _manifest_of(workdir, root)
    if found is None:
        return
    root, m = found
    for name in names:
        path = workdir / name
        rel = path.relative_to(root).as_posix()
        want = m["files"].get(rel)
        if want is None:
            raise RunError(f"{path}: not listed in {root / MANIFEST} (no hash to check it by)")
        if not path.is_file():
            raise RunError(f"{path}: missing (listed in {root / MANIFEST})")
        got = sha256(path)
        if got != want:
            raise RunError(f"{path} is damaged: its sha256 {got[:16]}... differs from "
                           f"{want[:16]}... in {root / MANIFEST}; restore the file (git "
                           f"checkout) or export the run again")


def _exported_step(workdir: Path) -> int:
    import numpy as np

    path = workdir / PARAMS
    try:
        with np.load(path) as z:
            return int(z[STEP_KEY])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise RunError(f"{path}: unreadable exported parameters ({e})") from None


def export_params(workdir, dest, *, dtype="float16", best: bool = False) -> dict:
    """Write the stage run's latest (best=True: best) parameters to dest/params.npz with
    its config.json: floating-point parameters cast to `dtype` (the model's other
    variables, batch-norm statistics, keep theirs), compressed. -> {'step', 'n_params',
    'bytes'}."""
    model, step, cfg = restore_params(workdir, best=best)
    return export_model(model, step, cfg, dest, dtype=dtype)


def export_model(model, step: int, cfg: dict, dest, *, dtype="float16") -> dict:
    """A stage's net (an nnx.Module of the task in cfg, e.g. a fine-tuned one) written as an
    exported run: dest/config.json (cfg) + params.npz, as export_params writes them."""
    import jax
    import numpy as np
    from flax import nnx

    _, params, rest = nnx.split(model, nnx.Param, ...)
    arrays = {STEP_KEY: np.asarray(step, np.int64)}
    n = 0
    for prefix, tree, cast in (("params", params, True), ("rest", rest, False)):
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            a = np.asarray(leaf)
            if cast and np.issubdtype(a.dtype, np.floating):
                a = a.astype(dtype)
                n += a.size
            arrays[prefix + jax.tree_util.keystr(path)] = a
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    write_text(dest / CONFIG, json.dumps(cfg, indent=1, sort_keys=True))
    atomic_write(dest / PARAMS, lambda f: write_npz(f, arrays))
    return {"step": step, "n_params": n, "bytes": (dest / PARAMS).stat().st_size}


def write_npz(f, arrays: dict) -> None:
    """arrays as an .npz in the open binary file f, each member LZMA-compressed (np.load
    reads it as any npz; ~3.5% smaller than np.savez_compressed's deflate on float16
    weights, which kept the zoo within its 20 MB)."""
    import numpy as np

    with zipfile.ZipFile(f, "w", zipfile.ZIP_LZMA) as zf:
        for key, value in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as out:
                np.lib.format.write_array(out, np.asanyarray(value), allow_pickle=False)


def _restore_exported(workdir: Path, graphdef, params, rest) -> tuple:
    """(model, step) from workdir/params.npz (its hash checked by the caller) into the
    abstract state, each leaf cast to the model's dtype; RunError naming the file and key
    when one is missing or misshapen."""
    import jax
    import numpy as np
    from flax import nnx

    path = workdir / PARAMS
    try:
        z = dict(np.load(path))
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise RunError(f"{path}: unreadable exported parameters ({e})") from None
    trees = []
    for prefix, tree in (("params", params), ("rest", rest)):
        leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
        out = []
        for kp, leaf in leaves:
            key = prefix + jax.tree_util.keystr(kp)
            if key not in z:
                raise RunError(f"{path}: no {key!r} (exported from another net than "
                               f"{workdir / CONFIG} builds)")
            if tuple(z[key].shape) != tuple(leaf.shape):
                raise RunError(f"{path}: {key!r} has shape {z[key].shape}, the net of "
                               f"{workdir / CONFIG} needs {tuple(leaf.shape)}")
            out.append(jax.numpy.asarray(z[key].astype(leaf.dtype)))
        trees.append(jax.tree_util.tree_unflatten(treedef, out))
    if STEP_KEY not in z:
        raise RunError(f"{path}: no {STEP_KEY!r} (not an hmapjax export)")
    return nnx.merge(graphdef, *trees), int(z[STEP_KEY])


class Restored(NamedTuple):
    model: Any     # the nnx.Module with the run's parameters (and batch-norm statistics)
    step: int      # the checkpoint step restored
    config: dict   # the run's config.json


def _net(task: str, cfg: dict, workdir: Path):
    """The nnx module class and its config, built from the run config by the models' own
    from_config (the one place each stage's config becomes a net)."""
    from hmapjax.models import corrnet, detector, grouping, hourglass, refiner

    builders = {"heatmap": (hourglass.Hourglass, hourglass.from_config),
                "detector": (detector.Detector, detector.from_config),
                "refiner": (refiner.Refiner, refiner.from_config),
                "grouping": (grouping.Grouping, grouping.from_config),
                "corrnet": (corrnet.CorrNet, corrnet.from_config)}
    if task not in builders:
        raise RunError(f"task {task!r} is not a pipeline stage ({sorted(builders)}); "
                       f"hmapjax.train.restore_model rebuilds any task's train state")
    cls, from_config = builders[task]
    section = cfg.get(task)
    if not isinstance(section, dict):
        raise RunError(f"{workdir / CONFIG} has no '{task}' section")
    try:
        return cls, from_config(section)
    except KeyError as e:
        raise RunError(
            f"{workdir / CONFIG} has no '{task}.{e.args[0]}' (a run from an hmapjax before "
            f"the key): add it with the value the run was trained with, or rebuild the "
            f"whole train state with hmapjax.train.restore_model, which fills today's "
            f"defaults") from None


STAGE_TASKS = ("heatmap", "grouping", "corrnet", "detector", "refiner")


def restore_params(workdir, *, task: str | None = None, best: bool = False) -> Restored:
    """The net of a stage run (task heatmap, grouping or corrnet) with the parameters of its
    latest checkpoint that restores (the best by the run's best_metric with best=True);
    damaged steps are skipped with ckpt's DamagedCheckpointWarning. Only the parameters
    and the model's other variables are read, not the optimiser state. `task`: the task
    the caller expects (a RunError names both when the run is another's). An exported run
    (params.npz, no checkpoints) gives its one step, its files checked against the
    manifest above it (check_files)."""
    import jax
    import numpy as np
    from flax import nnx

    workdir = Path(workdir)
    exported = not ckpt.saved_steps(workdir / CHECKPOINTS) and (workdir / PARAMS).is_file()
    if exported:  # a damaged config is named as such, before it builds a net
        check_files(workdir)
    cfg = read_config(workdir)
    if task is not None and cfg.get("task") != task:
        raise RunError(f"{workdir}: a run of task {cfg.get('task')!r}, expected {task!r}")
    cls, net = _net(cfg.get("task"), cfg, workdir)
    abstract = nnx.eval_shape(lambda: cls(net, rngs=nnx.Rngs(0)))
    graphdef, params, rest = nnx.split(abstract, nnx.Param, ...)
    if exported:
        model, step = _restore_exported(workdir, graphdef, params, rest)
        return Restored(model, step, cfg)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = ckpt.abstract_like({"step": jax.ShapeDtypeStruct((), np.int32), "params": params,
                                 "rest": rest}, device)
    ckdir = workdir / CHECKPOINTS
    if not ckpt.saved_steps(ckdir):
        raise FileNotFoundError(f"no checkpoint in {ckdir}")
    with ckpt.Checkpoints(ckdir, keep=int(cfg.get("keep", 3)),
                          best_metric=cfg.get("best_metric") or None,
                          best_mode=cfg.get("best_mode", "min"), read_only=True) as ckpts:
        step, tree = (ckpts.restore_best if best else ckpts.restore_latest)(target,
                                                                            partial=True)
    return Restored(nnx.merge(graphdef, tree["params"], tree["rest"]), int(step), cfg)


# -- a run folder of stages --------------------------------------------------------------------

def find_stages(run_dir) -> dict:
    """{'stage1': {obj_id: workdir}, 'stage1_search': {obj_id: workdir} (config
    heatmap.windows "search": the nets for the search's windows), 'grouping': workdir,
    'corrnet': [workdir, ...], 'corrnet_nocc': [...]} (one CorrNet per object box) of the
    train workdirs (holding config.json and checkpoints/ or params.npz) one or two levels
    under run_dir, classified by task (stage 1 by heatmap.windows, corrnet by
    corrnet.correlation). A folder named obj_XXXXXX whose config is another
    object's is a ValueError; later duplicate stage-1 / grouping runs warn and are
    ignored (Estimator keeps the first CorrNet of each box)."""
    root = Path(run_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"run folder {root} does not exist")
    found: dict = {"stage1": {}, "stage1_search": {}}
    for cfg_path in sorted(list(root.glob(f"*/{CONFIG}")) + list(root.glob(f"*/*/{CONFIG}"))):
        wd = cfg_path.parent
        if not is_stage(wd):
            continue
        if (wd / PARAMS).is_file():
            check_files(wd, (CONFIG,))  # an exported run's damaged config is refused
        try:
            cfg = read_config(wd)
        except RunError as e:
            warnings.warn(f"{e}; skipped", stacklevel=2)
            continue
        task = cfg.get("task")
        named = re.fullmatch(r"obj_(\d+)", wd.name)
        if task == "heatmap":
            obj = int(cfg["heatmap"]["obj_id"])
            if named and int(named.group(1)) != obj:
                raise ValueError(f"{wd}: the folder is named for object {int(named.group(1))} "
                                 f"but its config.json trains object {obj} (heatmap.obj_id); "
                                 f"rename the folder obj_{obj:06d} or fix the config")
            windows = cfg["heatmap"].get("windows", "oracle")
            if windows not in ("oracle", "search"):
                raise RunError(f"{wd / CONFIG}: heatmap.windows={windows!r} is neither "
                               f"'oracle' nor 'search'")
            kind = "stage1" if windows == "oracle" else "stage1_search"
            if obj in found.setdefault(kind, {}):
                warnings.warn(f"{wd}: a second {kind} run of object {obj}, ignored",
                              stacklevel=2)
                continue
            found[kind][obj] = wd
        elif task == "corrnet":  # one per object box: a list
            name = "corrnet" if cfg["corrnet"].get("correlation", True) else "corrnet_nocc"
            obj = int(cfg["corrnet"].get("obj_id", 0) or 0)
            if named and int(named.group(1)) != obj:
                raise ValueError(f"{wd}: the folder is named for object {int(named.group(1))} "
                                 f"but its config.json trains a CorrNet of object {obj}'s box "
                                 f"(corrnet.obj_id); rename the folder or fix the config")
            found.setdefault(name, []).append(wd)
        elif task in ("grouping", "detector", "refiner"):
            if task in found:
                warnings.warn(f"{wd}: a second {task} run, ignored", stacklevel=2)
                continue
            found[task] = wd
    return found
