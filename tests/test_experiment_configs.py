"""Every config file in experiments/ runs as written on a fresh clone.

For each file with a get_config (heatmap.py, pg.py, corrnet.py, toy.py, and any new one):
every named variant loads (load_config) and builds its task, and every path it names is
either made by its task when absent (a dataset with a synth preset) or a file of the
repository (tracked by git: `runs/` is not, so a path there that nothing makes is one a
fresh clone lacks). Then each file's `test` variant runs through its data paths in a
temporary workdir: toy and pg train their few steps in the loop; heatmap prepares its
crop pool and evaluation windows from the shared lmo-tiny set (its dataset overridden,
rendered crops off: the renderer's compile alone is ~40 s) and corrnet draws a batch and
its loss: their full CLI runs with evaluation are the slow tests in test_heatmap_task.py
and test_corrnet.py.
"""

import functools
import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from experiment_module import load
from hmapjax.train import load_config, train
from hmapjax.train.config import to_flat_dict
from hmapjax.train.tasks import get_task

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "experiments"
CONFIG_FILES = sorted(p.name for p in EXPERIMENTS.glob("*.py")
                      if "def get_config" in p.read_text())

PATH_LEAF = re.compile(r"(dataset|datasets|cache|dir|path|file|folder)$")
"""Config leaves (last key part) that name files (dataset, eval_datasets, cache,
eval_cache, ...); a string leaf starting with runs/, ./ or / is taken for a path too."""


def _module(name):
    return load(name[:-3])


def variants(name):
    """The variants a config file names: None (its default), its ARGS, and the paper's
    names it accepts (corrnet.PAPER_NAMES, pg.PAPER_CONFIGS)."""
    m = _module(name)
    out = [None]
    for v in (list(getattr(m, "ARGS", ())) + list(getattr(m, "PAPER_NAMES", ()))
              + list(getattr(m, "PAPER_CONFIGS", ()))):
        if v not in out:
            out.append(v)
    return out


CASES = [(f, v) for f in CONFIG_FILES for v in variants(f)]


@functools.cache
def tracked():
    """Paths git tracks (files and every folder above one), relative to the repo."""
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True,
                           check=True).stdout.split()
    out = set(files)
    for f in files:
        out.update(str(p) for p in Path(f).parents if str(p) != ".")
    return out


def named_paths(flat):
    """(key, path) for every non-empty path the flat config names."""
    for key, value in flat.items():
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, str) and v and (PATH_LEAF.search(key.rsplit(".", 1)[-1])
                                             or v.startswith(("runs/", "./", "/"))):
                yield key, v


def made_by_task(flat, key):
    """A dataset the task synthesises when absent: a sibling synth_preset is set."""
    group, _, leaf = key.rpartition(".")
    return leaf == "dataset" and bool(flat.get(f"{group}.synth_preset"))


def in_repo(path):
    p = Path(path)
    if p.is_absolute():
        try:
            p = p.resolve().relative_to(REPO)
        except ValueError:
            return False
    return str(p).rstrip("/") in tracked()


def test_every_config_file_is_covered():
    assert {"corrnet.py", "heatmap.py", "pg.py", "toy.py"} <= set(CONFIG_FILES)
    assert len(CASES) >= 4 + 7 + 9 + 2  # corrnet 5 + 2 paper names, heatmap 7, pg 16 + 3


@pytest.mark.parametrize("name,arg", CASES, ids=[f"{f[:-3]}:{v}" for f, v in CASES])
def test_variant_resolves_and_names_only_paths_a_fresh_clone_has(name, arg):
    spec = f"{EXPERIMENTS / name}" + (f":{arg}" if arg else "")
    config = load_config(spec)
    flat = to_flat_dict(config)
    for key, path in named_paths(flat):
        assert made_by_task(flat, key) or in_repo(path), (
            f"{name}:{arg} names {key}={path!r}: nothing makes it and the repo lacks it")
    # inputs a task needs named: a cache to read, the dataset of the object's box
    if flat.get("grouping.source") == "cache":
        assert flat.get("grouping.cache"), f"{name}:{arg}: source 'cache' without a cache"
    if flat.get("corrnet.obj_id"):
        assert flat.get("corrnet.dataset"), f"{name}:{arg}: corrnet.obj_id without a dataset"
    if config.task == "heatmap":
        assert flat["heatmap.synth_preset"] or in_repo(flat["heatmap.dataset"])
    assert get_task(config) is not None  # every field is one its task accepts


def test_paper_names_are_the_short_ones():
    c = lambda a: to_flat_dict(load_config(f"{EXPERIMENTS}/corrnet.py:{a}"))  # noqa: E731
    assert c("CorrNet") == c("cc") and c("CorrNet w/o CC") == c("nocc")
    assert c("CorrNet")["corrnet.correlation"] is True
    assert c("CorrNet w/o CC")["corrnet.correlation"] is False
    assert c("CorrNet")["corrnet.model"] == "paper" and c("cc-small")["corrnet.model"] == "small"
    with pytest.raises(ValueError, match="CorrNet w/o CC"):  # the error lists the names
        load_config(f"{EXPERIMENTS}/corrnet.py:CorrNet w/o cc")


def test_the_cli_takes_a_quoted_paper_name(tmp_path, capsys):
    from hmapjax import cli

    # `hmapjax train --config "experiments/corrnet.py:CorrNet w/o CC"`: the shell passes
    # one argument; a bad override stops the run after the config is parsed, before training
    rc = cli.main(["train", "--config", f"{EXPERIMENTS}/corrnet.py:CorrNet w/o CC",
                   "--workdir", str(tmp_path / "w"), "--config.corrnet.nope=1"])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown config key 'corrnet.nope'" in err and "unknown arg" not in err


def _log(workdir):
    return [json.loads(x) for x in (Path(workdir) / "log.jsonl").read_text().splitlines()]


def test_toy_test_variant_trains(tmp_path):
    c = load_config(f"{EXPERIMENTS}/toy.py:test")
    res = train(c, tmp_path)
    losses = [x["loss"] for x in _log(tmp_path) if "loss" in x]
    assert len(losses) == c.steps // c.log_every and losses[-1] < losses[0]
    assert res.evals and np.isfinite(res.evals[-1]["eval"]["val_mse"])


def test_pg_test_variant_trains_on_simulated_windows(tmp_path):
    c = load_config(f"{EXPERIMENTS}/pg.py:test")
    assert c.grouping.source == "sim" and not c.grouping.cache
    res = train(c, tmp_path)
    ev = res.evals[-1]["eval"]
    assert ev["simulated"] == 1.0 and 0.0 <= ev["fps_pg"] <= 100.0
    assert (tmp_path / "checkpoints" / str(c.steps)).is_dir()


def test_heatmap_test_variant_prepares_its_data(lmo_tiny, tmp_path, monkeypatch):
    # The test variant's prepare() as it is, with the shared set in place of its lm-tiny-30:
    # the dataset, the train frames the pool cuts, the pool file in the workdir and the
    # evaluation windows. Only the pool's crops are stubbed (zeros of their shapes): cutting
    # and rendering them compiles for ~10 s, and test_heatmap_task.py runs them.
    from hmapjax.data.crops import load_object_frames
    from hmapjax.train import heatmap_task

    built = []

    def pool_stub(root, obj_id, n, cfg, seed=0, progress=True, splits=("train",)):
        frames = load_object_frames(root, obj_id, splits[0], max_frames=4)  # the real read
        built.append((Path(root), obj_id, n, cfg.size, len(frames["rgb"]), tuple(splits)))
        S = cfg.size
        return {"images": np.zeros((n, S, S, 3), np.uint8), "mask": np.zeros((n, S, S), bool),
                "uv": np.zeros((n, 8, 2), np.float32), "synthetic": np.zeros(n, bool)}

    monkeypatch.setattr(heatmap_task, "build_crop_pool", pool_stub)
    c = load_config(f"{EXPERIMENTS}/heatmap.py:test", [
        f"--config.heatmap.dataset={lmo_tiny}", "--config.heatmap.synth_preset="])
    assert c.heatmap.eval_datasets == ("",)  # evaluated on its own training set
    task = get_task(c)
    task.prepare(c, tmp_path)
    assert [b[:4] for b in built] == [(lmo_tiny, c.heatmap.obj_id, c.heatmap.pool_size,
                                       task.net.heatmap_size)]
    assert built[0][4] >= 1  # train frames holding the object
    assert built[0][5] == ("train",)  # the real crops of the train split alone (the default)
    assert len(list(tmp_path.glob(f"crop_pool_obj{c.heatmap.obj_id}_*.npz"))) == 1
    assert task.pool["images"].shape[0] == c.heatmap.pool_size
    assert [name for name, _ in task.eval_sets] == ["val"]
    assert 0 < task.eval_sets[0][1].images.shape[0] <= c.heatmap.eval_windows


def test_corrnet_test_variant_draws_its_batches():
    # its pools are drawn on device (no file); the loss and the evaluation on them are
    # test_corrnet.py's
    import jax

    c = load_config(f"{EXPERIMENTS}/corrnet.py:test")
    task = get_task(c)
    b = task.batch(c, jax.random.PRNGKey(0), 0)
    n = 8 * 60
    assert b["uv"].shape == (c.batch_size, n, 2) and b["xyz"].shape == (c.batch_size, n, 3)
    assert 0.9 < float(np.mean(b["valid"])) <= 1.0 and 0.1 < float(np.mean(b["inlier"])) < 0.4
    assert int(b["step"]) == 0


def test_the_path_ends_at_the_first_py_colon(tmp_path):
    # a folder with a colon in its name, and an arg with spaces and a colon
    d = tmp_path / "a:b"
    d.mkdir()
    (d / "cfg.py").write_text(
        "from hmapjax.train.config import default_config\n"
        "def get_config(arg=None):\n"
        "    c = default_config()\n"
        "    c.task = arg or 'none'\n"
        "    return c\n")
    assert load_config(f"{d}/cfg.py").task == "none"
    assert load_config(f"{d}/cfg.py:").task == "none"
    assert load_config(f"{d}/cfg.py:X w/o Y: z").task == "X w/o Y: z"
