"""experiments/search_variants.py: a variant's run is the zoo run with one stage replaced,
that stage trained with the variant's recipe and its section's overrides."""

import json
from functools import partial

import numpy as np
import pytest

from experiment_module import load


def _zoo(root):
    sv = load("search_variants")
    for name in sv.STAGES:
        p = root / name
        if name.endswith(".json"):
            p.write_text("{}")
        else:
            (p / "obj_000001").mkdir(parents=True)
            (p / "obj_000001" / "marker").write_text(name)
    return sv


def _trained(tmp_path, monkeypatch, variant):
    """(run, [(spec, overrides, workdir)]): search_variants.train(variant) on a fake zoo run,
    its training recorded, not run."""
    zoo, work = tmp_path / "zoo", tmp_path / "work"
    sv = _zoo(zoo)
    import demo  # experiments/demo.py, on sys.path once load() has run

    calls = []
    monkeypatch.setattr(demo, "_train", lambda spec, over, wd, log: calls.append((spec, over, wd)))
    monkeypatch.setattr(sv, "dataset", lambda name, w: tmp_path / "data")
    run = sv.train(variant, work=work, zoo_run=zoo, log=lambda *a: None)
    assert run == work / f"{variant}-run"
    return sv, run, calls


def test_a_detector_variant_trains_the_detector_and_copies_every_other_stage(tmp_path,
                                                                           monkeypatch):
    sv, run, calls = _trained(tmp_path, monkeypatch, "det3000")
    copied = {p.name for p in run.iterdir()}
    assert copied == set(sv.STAGES) - {"detector"}
    assert (run / "refiner" / "obj_000001" / "marker").read_text() == "refiner"
    ((spec, over, wd),) = calls
    assert (spec, wd) == ("detector.py:fast", run / "detector")
    assert over == [f"--config.detector.dataset={tmp_path / 'data'}",
                    "--config.detector.obj_ids=(1, 2, 3, 4, 5)", "--config.steps=3000"]
    # its table's label reads the steps the run was trained for
    (run / "detector").mkdir()
    (run / "detector" / "config.json").write_text(json.dumps({"steps": 3000}))
    assert sv._label(run, "det3000") == "det3000 (detector, 3000 steps)"


def test_a_refiner_variant_keeps_the_zoos_detector(tmp_path, monkeypatch):
    sv, run, calls = _trained(tmp_path, monkeypatch, "sharp128")
    assert {p.name for p in run.iterdir()} == set(sv.STAGES) - {"refiner"}
    assert (run / "detector" / "obj_000001" / "marker").read_text() == "detector"
    ((spec, over, wd),) = calls
    assert spec == "refiner.py:sharp" and wd == run / "refiner"
    assert over[0].startswith("--config.refiner.dataset=") and over[-1] == \
        "--config.refiner.hidden=128"


def test_a_plain_eval_scores_the_pipelines_own_choice_among_candidates():
    from hmapjax.pipeline.search import SearchConfig

    sv = load("search_variants")
    assert sv.RERANK == (SearchConfig().rerank,)
    assert sv.RECENTRE == (SearchConfig().recentre,)


def test_only_a_variant_trained_to_its_end_is_evaluated(tmp_path, monkeypatch):
    # a killed training (its newest checkpoint short of its config's steps) is not a
    # variant's result: not among the default rows, and named with its step when asked for
    import json

    sv = load("search_variants")
    work = tmp_path / "work"
    wd = sv.run_dir(work, "det6000") / "detector"
    (wd / "checkpoints" / "3000").mkdir(parents=True)
    (wd / "checkpoints" / "3500.orbax-checkpoint-tmp-1").mkdir()  # a save cut short
    (wd / "config.json").write_text(json.dumps({"task": "detector", "steps": 6000}))
    assert sv.progress(work, "det6000") == (3000, 6000)
    assert sv.progress(work, "det3000") == (None, None)
    assert not sv.finished(work, "det6000") and not sv.finished(work, "det3000")
    monkeypatch.setattr(sv, "dataset", lambda *a: pytest.fail("the data read (or made)"))
    with pytest.raises(SystemExit, match="step 3000 of 6000"):  # before the data
        sv.evaluate("val", ["det6000"], work=work, out=tmp_path / "out")
    (wd / "checkpoints" / "6000").mkdir()
    assert sv.finished(work, "det6000")


def test_a_combination_runs_one_variants_detector_with_anothers_refiner(tmp_path):
    zoo, work = tmp_path / "zoo", tmp_path / "work"
    sv = _zoo(zoo)
    for v, stage in (("det6000", "detector"), ("sharp128", "refiner")):
        (sv.run_dir(work, v) / stage).mkdir(parents=True)
        (sv.run_dir(work, v) / stage / "marker").write_text(v)
    run = sv.combined("det6000+sharp128", work=work, zoo_run=zoo)
    assert run == work / "det6000-and-sharp128-run"
    assert {p.name for p in run.iterdir()} == set(sv.STAGES)
    assert (run / "detector" / "marker").read_text() == "det6000"
    assert (run / "refiner" / "marker").read_text() == "sharp128"
    assert (run / "grouping" / "obj_000001" / "marker").read_text() == "grouping"
    (sv.run_dir(work, "sharp128") / "refiner" / "marker").write_text("retrained")
    assert (sv.combined("det6000+sharp128", work=work, zoo_run=zoo) / "refiner" /
            "marker").read_text() == "retrained"  # links: never older than its parts
    assert sv.combined("det6000", work=work, zoo_run=zoo) == sv.run_dir(work, "det6000")
    for bad, says in (("det3000+det6000", "two variants of one stage"),
                      ("det6000+blur", "'blur'")):
        with pytest.raises(ValueError, match=says):
            sv.parts(bad)
    with pytest.raises(SystemExit):  # the CLI names the bad variant before any work
        sv.main(["eval", "--variants", "det6000+blur"])


def test_an_evaluated_row_is_read_back_until_what_it_depends_on_changes(tmp_path,
                                                                       monkeypatch):
    import dataclasses
    import os
    from types import SimpleNamespace

    from hmapjax.pipeline.search import SearchConfig

    zoo, work, data = tmp_path / "zoo", tmp_path / "work", tmp_path / "data"
    sv = _zoo(zoo)
    data.mkdir()
    calls = []

    def scores(est, run, data, split, mode):
        calls.append((run, split, mode))
        return {"iou": np.arange(3.0) + len(calls)}

    monkeypatch.setattr(sv, "scores", scores)
    est = SimpleNamespace(search_config=SearchConfig(), config={"radius": 2})
    row = partial(sv.cached_scores, run=zoo, data=data, split="val", work=work,
                  log=lambda *a: None)
    first = row(est, mode="search")
    np.testing.assert_array_equal(row(est, mode="search")["iou"], first["iou"])
    assert len(calls) == 1  # read back, not evaluated again
    row(est, mode="oracle")
    other = SimpleNamespace(search_config=dataclasses.replace(SearchConfig(), rerank=1),
                            config=est.config)
    row(other, mode="search")
    assert len(calls) == 3  # another mode, another choice: rows of their own
    marker = zoo / "refiner" / "obj_000001" / "marker"
    marker.write_text("retrained")
    os.utime(marker, ns=(1, 1))
    assert row(est, mode="search")["iou"][0] == 4.0 and len(calls) == 4  # a stage changed
    (data / "scene_gt.json").write_text("{}")  # the data rebuilt in place
    assert row(est, mode="search")["iou"][0] == 5.0 and len(calls) == 5
    assert len(list((work / sv.CACHE).glob("*.pkl"))) == 5
    assert not list((work / sv.CACHE).glob("*.partial"))


def test_detpbr_trains_det3000s_recipe_on_five_times_the_train_pbr_frames(tmp_path,
                                                                          monkeypatch):
    zoo, work = tmp_path / "zoo", tmp_path / "work"
    sv = _zoo(zoo)
    import demo
    import zoo as zoo_runs

    calls, asked = [], []
    monkeypatch.setattr(demo, "_train", lambda spec, over, wd, log: calls.append((spec, over)))
    monkeypatch.setattr(sv, "dataset", lambda name, w: asked.append(name) or tmp_path / name)
    sv.train("detpbr", work=work, zoo_run=zoo, log=lambda *a: None)
    assert asked == ["lmo-tiny-pbr"]
    ((spec, over),) = calls
    assert spec == "detector.py:fast" and over == [
        f"--config.detector.dataset={tmp_path / 'lmo-tiny-pbr'}",
        "--config.detector.obj_ids=(1, 2, 3, 4, 5)", "--config.steps=3000"]
    assert zoo_runs.DETECTOR_PBR_FRAMES == 5 * zoo_runs.PBR_FRAMES
