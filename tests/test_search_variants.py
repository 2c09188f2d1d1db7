"""experiments/search_variants.py: a variant's run is the zoo run with one stage replaced,
that stage trained with the variant's recipe and its section's overrides."""

import json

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
