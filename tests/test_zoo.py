"""The reference runs shipped in zoo/ (experiments/zoo.py made them): each run's files match
its manifest's sha256, its parameters are float16, it stays within the 20 MB budget, and
it reproduces its manifest's verify numbers (per object the median peak error and each
window's 2-D error of DeepHMap and DeepHMap++) on the manifest's verify windows, which are
the tests' own lmo-tiny fixture (tests/conftest.py: the preset with seed 3), within
hmapjax.zoo.VERIFY_TOL_PX / VERIFY_REL. The refusal of damaged files is tested on an
export of the quick demo run (tests/test_pipeline.py)."""

from pathlib import Path

import numpy as np

from experiment_module import load
from hmapjax import bop, cli, runs, zoo

REPO = Path(__file__).resolve().parent.parent
BUDGET_BYTES = 20e6


def _shipped():
    rows = zoo.list_runs()
    assert rows, f"no zoo run under {zoo.ROOT}"
    return rows


def test_the_zoo_ships_every_stage_of_every_object_in_float16_within_budget(capsys, tmp_path,
                                                                            monkeypatch):
    rows = {r["name"]: r for r in _shipped()}
    assert "lmo-tiny" in rows
    assert sum(r["bytes"] for r in rows.values()) <= BUDGET_BYTES
    run = Path(rows["lmo-tiny"]["path"])
    m = zoo.read_manifest(run)
    assert m["objects"] == [1, 2, 3, 4, 5] and m["lm_tiny_objects"] == [1, 2, 3]
    found = runs.find_stages(run)
    assert sorted(found["stage1"]) == m["objects"] and "grouping" in found
    for kind in ("corrnet", "corrnet_nocc"):
        objs = sorted(runs.read_config(wd)["corrnet"]["obj_id"] for wd in found[kind])
        assert objs == m["objects"], kind
    for rel, entry in m["stages"].items():
        assert entry["step"] == entry["steps"] == runs.latest_step(run / rel), rel
        assert entry["train_s"] > 0, rel
        with np.load(run / rel / runs.PARAMS) as z:
            floats = {z[k].dtype for k in z.files if k.startswith("params")
                      and z[k].dtype.kind == "f"}
        assert floats == {np.dtype(np.float16)}, rel
    assert cli.main(["zoo", "list"]) == 0
    assert f"{run}: objects [1, 2, 3, 4, 5]" in capsys.readouterr().out
    # a dataset of fewer objects (lm-tiny's 1-3): the run's own models_info gives the rest,
    # nothing is read from the training machine's folders (not on a fresh clone)
    from hmapjax.pipeline.estimator import Estimator

    monkeypatch.chdir(tmp_path)
    own = bop.load_models_info(run / "models_info.json")
    est = Estimator.from_run(run, models_info={1: own[1]})
    def boxes(mi):
        return {o: (v.mins.tolist(), v.sizes.tolist(), v.diameter) for o, v in mi.items()}

    assert boxes(est.models_info) == boxes(own) and sorted(est.stage1) == m["objects"]


_module = load


def test_every_shipped_run_matches_its_hashes_and_reproduces_its_verify_windows(lmo_tiny):
    """... and the demo's last step labels and tabulates it (experiments/demo.py:zoo_title,
    experiments/table_pipeline.py:table, here on the verify windows' evaluation)."""
    for row in _shipped():
        run = Path(row["path"])
        assert zoo.check_hashes(run) == [], run
        spec = zoo.read_manifest(run)["verify"]
        assert spec["dataset"] == {"preset": "lmo-tiny", "seed": 3}  # the fixture's
        ev = zoo.rescore(run, lmo_tiny, spec)
        got = zoo.verify_numbers(ev)
        assert zoo.compare(got, spec["numbers"], str(run)) == []
        short = {o: {**v, "proj2d_px": {"deephmap": v["proj2d_px"]["deephmap"][:1]}}
                 for o, v in got.items()}  # a method missing, a window missing: named
        assert any("deephmappp: 0 windows re-scored" in p
                   for p in zoo.compare(short, spec["numbers"], "x"))
        assert any("deephmap: 1 windows re-scored" in p
                   for p in zoo.compare(short, spec["numbers"], "x"))
        # and the numbers are the method's, not noise: stage 1 places the corners (the
        # median object's median peak error a few px; chance is ~30 px)
        assert np.median([o["peak_err_px"] for o in got.values()]) < 10.0
    title = _module("demo").zoo_title(zoo.ROOT / "lmo-tiny", lmo_tiny)
    assert title.startswith("Reference runs (zoo/lmo-tiny: every stage of objects 1, 2, 3, "
                            "4, 5, trained for ")
    md, rows, _ = _module("table_pipeline").table(ev, title)
    assert [r["obj_id"] for r in rows] == [*ev.objects, "mean"]
    lines = [x for x in md.splitlines() if x.startswith("| ") and "object" not in x]
    assert [x.split(" | ")[0] for x in lines] == ["| 1", "| 2", "| 3", "| 4", "| 5", "| mean"]
    r2 = next(r for r in rows if r["obj_id"] == 2)
    want = np.mean(np.asarray(ev.objects[2].poses["deephmap"]["proj2d_px"]) < 5.0)
    assert r2["deephmap_proj2d_5px"] == want
