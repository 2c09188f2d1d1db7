"""The whole pipeline (experiments/demo.py --quick: every stage's `test` config, a few steps)
on a tiny generated dataset, then `hmapjax eval` on it and on a BOP folder built by hand
(several scenes, a K per image, objects without a stage-1 model), and its bad inputs.
The numbers of such short runs mean nothing; the files and their consistency do."""

import csv
import dataclasses
import importlib.util
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from hmapjax import cli
from hmapjax.data import bop
from hmapjax.data.bop_write import write_camera, write_image, write_scene
from hmapjax.pipeline.backend import METHODS

REPO = Path(__file__).resolve().parent.parent


def _demo_module():
    spec = importlib.util.spec_from_file_location("hmapjax_demo", REPO / "experiments" / "demo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def demo_run(lmo_tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    summary = _demo_module().run(out, quick=True, dataset=lmo_tiny, log=lambda *a: None)
    return out, summary


def _gt_windows(root, split, obj_id):
    return {(int(s.name), im.im_id) for s, im, _, _ in bop.iter_instances(root, split, obj_id, 0.1)}


def test_demo_chain_writes_every_artefact(demo_run, lmo_tiny):
    out, summary = demo_run
    (ev,) = (out / "eval").iterdir()
    name = ev.name  # DATASET-SPLIT
    rows = list(csv.DictReader(open(ev / "results.csv")))
    assert {r["method"] for r in rows} == set(METHODS)  # the run has every stage
    assert {r["obj_id"] for r in rows} == {"2", "mean"}
    gt = _gt_windows(lmo_tiny, "test", 2)
    for m in METHODS:
        res = bop.read_results_csv(ev / f"{m}_{name}.csv")
        assert all(r.obj_id == 2 and (r.scene_id, r.im_id) in gt for r in res)
        assert all(np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-4) for r in res)
        n = int(next(r["windows"] for r in rows if r["method"] == m and r["obj_id"] == "2"))
        assert n == len(gt) and len(res) <= n
    for png in ("curves.png", "overlays.png", "grouping.png"):
        assert cv2.imread(str(ev / png)) is not None, png
    s = json.loads((ev / "summary.json").read_text())
    assert s["oracle_windows"] and s["verdict"] == summary["verdict"]
    assert "DeepHMap" in s["verdict"]
    table = (ev / "results.md").read_text()
    assert all(m.label in table for m in METHODS.values())
    runtime = (ev / "runtime.md").read_text()
    assert "heatmaps (64 patches)" in runtime and "CorrNet + pose" in runtime
    # Each stage's own held-out score, as its run logged it (here: the 6-step test runs).
    stages = [x for x in (ev / "stages.md").read_text().splitlines()
              if x.startswith("| 3: CorrNet |")]
    logged = (out / "corrnet" / "log.jsonl").read_text().splitlines()
    last = [json.loads(x)["eval"] for x in logged if '"eval"' in x][-1]
    assert len(stages) == 1 and f"RANSAC {100 * last['ransac_proj2d_5px']:.1f}%" in stages[0]


def _hand_built(lmo_tiny, dst, shift_width=0):
    """A BOP folder written file by file: the test images of lmo_tiny cropped at a
    different offset per image (so each has its own K) and split into two scenes."""
    shutil.copytree(Path(lmo_tiny) / "models", dst / "models")
    cam = bop.load_camera(lmo_tiny)
    W, H = cam.width - 40, cam.height - 30
    scene = bop.load_scene(bop.scene_path(lmo_tiny, "test", bop.list_scenes(lmo_tiny / "test")[0]))
    ims = sorted(scene.images.values(), key=lambda im: im.im_id)
    for k, im in enumerate(ims):
        dx, dy = 5 * k % 40, 3 * k % 30
        rgb = bop.load_image(scene.path, im.im_id)[dy:dy + H, dx:dx + W]
        im.K = im.K.copy()
        im.K[0, 2] -= dx
        im.K[1, 2] -= dy
        for g in im.gts:  # GTInfo is frozen, its boxes are arrays
            g.info.bbox_obj[:2] -= [dx, dy]
            g.info.bbox_visib[:2] -= [dx, dy]
        sdir = dst / "test" / f"{7 + k % 2:06d}"
        write_image(bop.rgb_path(sdir, im.im_id), rgb)
    for s in (0, 1):
        write_scene(dst / "test" / f"{7 + s:06d}", [i for k, i in enumerate(ims) if k % 2 == s])
    write_camera(dst, dataclasses.replace(cam, width=W + shift_width, height=H))
    return dst


def test_eval_reads_a_bop_folder_it_did_not_write(demo_run, lmo_tiny, tmp_path, capsys):
    run, _ = demo_run
    data = _hand_built(lmo_tiny, tmp_path / "handmade")
    with pytest.warns(UserWarning, match=r"objects \[1, 3, 4, 5\] have no stage-1 model"):
        rc = cli.main(["eval", "--dataset", str(data), "--run", str(run), "--quiet",
                       "--no-timings", "--methods", "deephmap", "deephmappp",
                       "--out", str(tmp_path / "ev")])
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "ev" / "results.csv")))
    assert {r["method"] for r in rows} == {"deephmap", "deephmappp"}
    res = bop.read_results_csv(tmp_path / "ev" / "deephmap_handmade-test.csv")
    assert {r.scene_id for r in res} <= {7, 8}
    assert "DeepHMap (max + RANSAC)" in capsys.readouterr().out


def test_bad_inputs_get_clear_errors(demo_run, lmo_tiny, tmp_path, capsys):
    run, _ = demo_run
    (tmp_path / "empty").mkdir()
    assert cli.main(["eval", "--dataset", str(tmp_path / "empty"), "--run", str(run)]) == 2
    assert "missing models/models_info.json, test" in capsys.readouterr().err

    data = _hand_built(lmo_tiny, tmp_path / "wrongsize", shift_width=16)
    assert cli.main(["eval", "--dataset", str(data), "--run", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "/rgb/" in err and ".png" in err and "camera.json says" in err

    partial = tmp_path / "partial"
    partial.mkdir()
    for stage in ("stage1", "corrnet"):
        (partial / stage).symlink_to(run / stage)
    assert cli.main(["eval", "--dataset", str(lmo_tiny), "--run", str(partial), "--quiet",
                     "--methods", "deephmappp"]) == 2
    err = capsys.readouterr().err
    assert "no grouping, corrnet_nocc run" in err
    assert "still run: deephmap, max-dlt, max-corrnet" in err
    assert "needs a stage this run lacks" in err

    from hmapjax.pipeline.estimator import check_image_camera

    with pytest.raises(ValueError, match="outside the 320 x 240 image"):
        check_image_camera(np.zeros((240, 320, 3), np.uint8), bop.load_camera(lmo_tiny).K)


def test_predict_cuts_the_oracle_windows_and_searches_the_frame(demo_run, lmo_tiny):
    from hmapjax.pipeline.estimator import Estimator
    from hmapjax.pipeline.evaluate import oracle_windows

    run, _ = demo_run
    est = Estimator.from_run(run)
    sdir, im, _, g = next(bop.iter_instances(lmo_tiny, "test", 2, 0.1))
    rgb = bop.load_image(sdir, im.im_id)
    # predict's window for the GT box is the harness's oracle window (and training's cut)
    win, A = est.windows(rgb, im.K, 2, [g.info.bbox_obj])
    ref = oracle_windows(lmo_tiny, 2, "test", size=est.stage1[2].size, max_windows=1)
    np.testing.assert_allclose(np.asarray(win[0]), np.asarray(ref.images[0]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(A[0]), ref.A[0], atol=1e-4)

    out = est.predict(rgb, im.K, [2], boxes={2: g.info.bbox_obj}, methods=["max-dlt"])
    p = out[2]["max-dlt"]
    assert p["R"].shape == (3, 3) and p["t"].shape == (3,) and isinstance(p["valid"], bool)
    assert np.allclose(p["R"] @ p["R"].T, np.eye(3), atol=1e-4)
    assert set(out["timings_ms"]) == {"stage1", "max-dlt"}
    with pytest.raises(KeyError, match="no stage-1 model for object 5"):
        est.predict(rgb, im.K, [5], boxes={5: g.info.bbox_obj})


@pytest.mark.slow
def test_sliding_window_search_stays_in_the_frame(demo_run, lmo_tiny):
    # no box: windows of the object's size at three depths over the whole frame (~1 min)
    from hmapjax.pipeline.estimator import Estimator

    est = Estimator.from_run(demo_run[0])
    sdir, im, _, g = next(bop.iter_instances(lmo_tiny, "test", 2, 0.1))
    rgb = bop.load_image(sdir, im.im_id)
    box, score = est.search_window(rgb, im.K, 2)
    H, W = rgb.shape[:2]
    assert 0 <= box[0] and box[0] + box[2] <= W + 1 and 0 <= box[1] and box[1] + box[3] <= H + 1
    assert np.isfinite(score)
    out = est.predict(rgb, im.K, [2], methods=["max-dlt"])
    assert np.isfinite(out[2]["max-dlt"]["t"]).all()
