"""The whole pipeline (experiments/demo.py --quick: every stage's `test` config, a few steps)
on a tiny generated dataset, then `hmapjax eval` on it and on a BOP folder built by hand
(several scenes, a K per image, objects without a stage-1 model), and its bad inputs.
The numbers of such short runs mean nothing; the files and their consistency do."""

import csv
import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from experiment_module import load
from hmapjax import bop, cli
from hmapjax.bop.write import write_camera, write_image, write_scene
from hmapjax.pipeline.backend import METHODS
from hmapjax.pipeline.baselines import RANSAC_DEFINITION

REPO = Path(__file__).resolve().parent.parent


def _demo_module():
    return load("demo")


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
    for png, width in (("curves.png", 400), ("overlays.png", 900), ("grouping.png", 900)):
        img = cv2.imread(str(ev / png))  # decodes, at a size where peaks can be seen
        assert img is not None and img.shape[1] >= width and img.shape[0] >= 380, png
    s = json.loads((ev / "summary.json").read_text())
    assert s["oracle_windows"] and s["verdict"] == summary["verdict"]
    assert "DeepHMap" in s["verdict"]
    table = (ev / "results.md").read_text()
    assert all(m.label in table for m in METHODS.values())
    assert RANSAC_DEFINITION in table.splitlines() and s["definitions"] == [RANSAC_DEFINITION]
    runtime = (ev / "runtime.md").read_text()
    assert "heatmaps (64 patches)" in runtime and "CorrNet + pose" in runtime
    # Each stage's own held-out score, as its run logged it (here: the 6-step test runs).
    # Both CorrNets on the same held-out pools of both kinds: the same RANSAC numbers.
    stages = [x for x in (ev / "stages.md").read_text().splitlines() if x.startswith("| 3: ")]
    last = {}
    for name in ("corrnet", "corrnet_nocc"):
        logged = (out / name / "obj_000002" / "log.jsonl").read_text().splitlines()
        last[name] = [json.loads(x)["eval"] for x in logged if '"eval"' in x][-1]
    cc = last["corrnet"]
    assert len(stages) == 2 and stages[0].startswith("| 3: CorrNet |")
    ransac = (f"RANSAC {100 * cc['cc/ransac_proj2d_5px']:.1f}% / "
              f"{100 * cc['nocc/ransac_proj2d_5px']:.1f}%")
    assert all(ransac in row for row in stages)
    assert cc["corrnet_proj2d_5px"] == cc["cc/corrnet_proj2d_5px"]
    assert last["corrnet_nocc"]["corrnet_proj2d_5px"] == last["corrnet_nocc"][
        "nocc/corrnet_proj2d_5px"]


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


def test_the_search_windows_go_through_the_runs_stage1_search_net(demo_run, lmo_tiny):
    """predict_frames sends the frames whose window the search found through the object's
    stage1_search net and the frames with a given box through its stage1 net, each frame's
    result that of an estimator with that net alone, in frame order."""
    from functools import partial

    import jax
    from flax import nnx

    from hmapjax.models.hourglass import Hourglass
    from hmapjax.pipeline import backend as be
    from hmapjax.pipeline.estimator import Estimator

    est = Estimator.from_run(demo_run[0])
    s1 = est.stage1[2]
    other = dataclasses.replace(s1, net=be.Net.of(Hourglass(s1.net.config, rngs=nnx.Rngs(5)),
                                                   s1.net.config))
    both = dataclasses.replace(est, stage1_search={2: other})
    alone = dataclasses.replace(est, stage1={2: other})
    sdir, im, _, g = next(bop.iter_instances(lmo_tiny, "test", 2, 0.1))
    rgb, box = bop.load_image(sdir, im.im_id), np.asarray(g.info.bbox_obj, np.float64)
    key = jax.random.PRNGKey(0)
    run = partial(Estimator.predict_frames, images=[rgb] * 3, K=im.K, obj_id=2,
                  methods=["max-dlt"], key=key)
    got = run(both, boxes=[None, box, None], searched=[(box, 1.0), None, (box, 1.0)])
    given = run(est, boxes=[box] * 3)["max-dlt"]
    searched = run(alone, boxes=[box] * 3)["max-dlt"]
    assert not np.allclose(given["t"][0], searched["t"][0], atol=1.0)  # the nets differ
    for i, ref in ((0, searched), (1, given), (2, searched)):
        np.testing.assert_allclose(got["max-dlt"]["t"][i], ref["t"][i], rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(got["max-dlt"]["R"][i], ref["R"][i], atol=1e-5)
    win, A = est.windows(rgb, im.K, 2, [box])
    np.testing.assert_array_equal(both.heatmaps(2, win, A, searched=True)[0],
                                  alone.heatmaps(2, win, A)[0])
    np.testing.assert_array_equal(both.heatmaps(2, win, A)[0], est.heatmaps(2, win, A)[0])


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


def test_a_corrnet_serves_its_own_objects_box_only(demo_run, lmo_tiny, tmp_path):
    from hmapjax.pipeline.estimator import Estimator

    out, _ = demo_run
    info = bop.load_models_info(lmo_tiny / "models" / "models_info.json")
    # the task took the box from the dataset (no hand-copied numbers) and recorded it
    cfg = json.loads((out / "corrnet" / "obj_000002" / "config.json").read_text())["corrnet"]
    assert cfg["obj_id"] == 2 and cfg["dataset"] == str(lmo_tiny)
    np.testing.assert_array_equal(cfg["mins"], info[2].mins)
    np.testing.assert_array_equal(cfg["sizes"], info[2].sizes)
    est = Estimator.from_run(out, models_info=info)
    assert sorted(est.corrnet) == sorted(est.corrnet_nocc) == [2]
    assert "deephmappp" in est.available_methods
    # data whose object 2 has another box: the CorrNet trained for object 2 is refused
    other = dict(info)
    other[2] = dataclasses.replace(info[2], sizes=info[2].sizes + 10.0)
    with pytest.raises(ValueError, match=r"a CorrNet of object 2's box \(mins .*\), but "
                                         r"object 2 of the data has the box \(mins"):
        Estimator.from_run(out, models_info=other)
    # a run from before the layout (one corrnet/ workdir, a hand-set box, no obj_id) serves
    # the objects whose box is its box: none here, and asking for it names both boxes
    old = tmp_path / "old"
    shutil.copytree(out / "stage1", old / "stage1", symlinks=True)
    for name in ("corrnet", "corrnet_nocc"):
        shutil.copytree(out / name / "obj_000002", old / name)
        c = json.loads((old / name / "config.json").read_text())
        c["corrnet"].pop("obj_id")
        c["corrnet"].pop("dataset")
        (old / name / "config.json").write_text(json.dumps(c))
    assert sorted(Estimator.from_run(old, models_info=info).corrnet) == [2]
    est = Estimator.from_run(old, models_info=other)
    assert est.corrnet == {} and "max-corrnet" not in est.available_methods
    with pytest.raises(ValueError, match=r"'max-corrnet' needs a corrnet of object 2's box "
                                         r"\(mins .* mm\); the run's corrnet boxes: .*old/"
                                         r"corrnet: \(mins"):
        est.nets(2, "max-corrnet")


# -- the BOP files re-scored from the files alone (no hmapjax code below this line's reader)

def _bop_gt(root: Path, split: str, obj_id: int, min_visib: float = 0.1) -> dict:
    """(scene_id, im_id) -> (R, t mm, K) of every GT instance of obj_id at least min_visib
    visible (BOP19's targets), read with json from scene_gt / _gt_info / _camera.json."""
    out = {}
    for sdir in sorted(p for p in (root / split).iterdir() if p.name.isdigit()):
        gts, infos, cams = (json.loads((sdir / f"scene_{n}.json").read_text())
                            for n in ("gt", "gt_info", "camera"))
        for im, rows in gts.items():
            for g, info in zip(rows, infos[im], strict=True):
                if g["obj_id"] == obj_id and info["visib_fract"] >= min_visib:
                    key = (int(sdir.name), int(im))
                    assert key not in out, f"{key}: two instances of {obj_id}, ambiguous"
                    out[key] = (np.reshape(g["cam_R_m2c"], (3, 3)), np.asarray(g["cam_t_m2c"]),
                                np.reshape(cams[im]["cam_K"], (3, 3)))
    return out


def _bop_rows(path: Path) -> dict:
    """(scene_id, im_id, obj_id) -> (R, t) of a BOP results CSV, read with csv."""
    out = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            key = (int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]))
            assert key not in out, f"{path.name}: two estimates for {key}"
            out[key] = (np.reshape([float(x) for x in r["R"].split()], (3, 3)),
                        np.array([float(x) for x in r["t"].split()]))
    return out


def _rescore(root: Path, split: str, csv_path: Path, obj_id: int):
    """(windows, 2-D projection 5 px, ADD(-S) 0.1 d) of one object from the files: the
    mesh's vertices (trimesh), models_info's diameter and symmetries (ADI, the mean
    nearest-neighbour distance, for a symmetric object), a missing estimate wrong."""
    import trimesh

    info = json.loads((root / "models" / "models_info.json").read_text())[str(obj_id)]
    pts = np.asarray(trimesh.load(root / "models" / f"obj_{obj_id:06d}.ply", process=False)
                     .vertices, np.float64)
    symmetric = bool(info.get("symmetries_discrete") or info.get("symmetries_continuous"))
    gt, est = _bop_gt(root, split, obj_id), _bop_rows(csv_path)
    assert {k[:2] for k in est if k[2] == obj_id} <= set(gt)  # no estimate without a target
    n2d = n3d = 0
    for (sid, im), (Rg, tg, K) in gt.items():
        if (sid, im, obj_id) not in est:
            continue
        Re, te = est[(sid, im, obj_id)]
        xe, xg = pts @ Re.T + te, pts @ Rg.T + tg
        ue, ug = xe @ K.T, xg @ K.T
        p2d = np.linalg.norm(ue[:, :2] / ue[:, 2:] - ug[:, :2] / ug[:, 2:], axis=-1).mean()
        if symmetric:
            e3d = np.linalg.norm(xg[:, None] - xe[None], axis=-1).min(1).mean()
        else:
            e3d = np.linalg.norm(xe - xg, axis=-1).mean()
        n2d += p2d < 5.0
        n3d += e3d < 0.1 * info["diameter"]
    return len(gt), n2d, n3d


def _assert_results_csv_rescored(eval_dir: Path, root: Path, split: str, obj_id: int):
    rows = list(csv.DictReader(open(eval_dir / "results.csv", newline="")))
    assert rows
    counts = {}
    for r in rows:
        name = f"{r['method']}_{eval_dir.name}.csv"
        n, k2d, k3d = _rescore(root, split, eval_dir / name, obj_id)
        assert int(r["windows"]) == n, r
        assert float(r["proj2d_5px"]) == pytest.approx(k2d / n, abs=1e-12), r
        assert float(r["add_0.1d"]) == pytest.approx(k3d / n, abs=1e-12), r
        counts[r["method"]] = (k2d, k3d)
    return counts


def test_bop_results_rescored_from_the_files_match_results_csv(demo_run, lmo_tiny, tmp_path,
                                                               monkeypatch):
    """The harness's results.csv against an independent reading of what it wrote (its BOP
    CSVs) and of the dataset: first the demo's own evaluation (6-step stages: ~0%), then
    one whose stage 1 is replaced by target heatmaps of the GT corners, some damaged
    (a corner's peak 25 px off, a blank window), so the percentages are neither 0 nor 100
    and differ by method."""
    from hmapjax.data.heatmaps import corner_heatmaps
    from hmapjax.pipeline import harness, report
    from hmapjax.pipeline.estimator import Estimator
    from hmapjax.pipeline.evaluate import oracle_windows
    from hmapjax.pipeline.stage1 import to_backend_size

    run, _ = demo_run
    (ev_dir,) = (run / "eval").iterdir()
    assert _assert_results_csv_rescored(ev_dir, lmo_tiny, "test", 2)

    made = {}

    def targets(self, obj_id, windows, A, n_patches=None, searched=False):  # stage 1 size
        if not made:
            size = windows.shape[1]
            made["win"] = win = oracle_windows(lmo_tiny, obj_id, "test", size=size)
            uv = win.uv.copy()
            uv[::2, 3] += 25.0  # every other window: corner 3's peak in the wrong place
            made["hm"] = np.array(corner_heatmaps(np.asarray(uv, np.float32), size)["heatmaps"])
            made["hm"][1] = 0.0  # no corner found: no estimate, counted wrong
        win, A = made["win"], np.asarray(A)
        idx = [int(np.argmin(np.abs(win.A - a).sum((1, 2)))) for a in A]
        assert np.allclose(win.A[idx], A, atol=1e-4)
        return to_backend_size(made["hm"][idx], A.astype(np.float32))

    monkeypatch.setattr(Estimator, "heatmaps", targets)
    with pytest.warns(UserWarning, match="have no stage-1 model"):
        ev = harness.evaluate(run, lmo_tiny, "test", methods=["deephmap", "max-dlt"],
                              progress=False, timings=False)
    out = tmp_path / report.bop_name(ev)
    report.write_results(ev, out)
    counts = _assert_results_csv_rescored(out, lmo_tiny, "test", 2)
    n = len(made["win"].ids)
    # RANSAC rejects the wrong peak's cluster, PnP on the 8 peaks follows it; both lose the
    # blank window
    assert 0 < counts["max-dlt"][0] < counts["deephmap"][0] == n - 1, counts
    # undamaged targets, through the same 64 -> 128 rescaling: every window within 5 px,
    # and within a pixel at the median (ADD's ceiling here is the depth a sub-pixel corner
    # error allows on an 82 mm object ~1 m away, far below 100%: not pinned)
    made["hm"] = np.array(corner_heatmaps(np.asarray(made["win"].uv, np.float32),
                                          made["hm"].shape[1])["heatmaps"])
    with pytest.warns(UserWarning, match="have no stage-1 model"):
        ev = harness.evaluate(run, lmo_tiny, "test", methods=["deephmap", "max-dlt"],
                              progress=False, timings=False)
    for m in ("deephmap", "max-dlt"):
        p = ev.objects[2].poses[m]
        assert p["ok"].all() and (p["proj2d_px"] < 5.0).all(), m
        assert np.median(p["proj2d_px"]) < 1.0, m


def test_restore_params_equals_the_whole_train_state_restore(demo_run, tmp_path):
    """runs.restore_params (the net from the models' from_config, the parameters alone)
    against train.restore_model (the whole TrainState with its optimiser): the same
    variables, bit for bit, for every stage; a CorrNet run from before the pool and ranking
    keys (config.json without them) still loads, with the values it was trained with."""
    import jax
    from flax import nnx

    from hmapjax import runs
    from hmapjax.pipeline import hypotheses
    from hmapjax.train import restore_model

    out, _ = demo_run

    def leaves(model):
        return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(
            x.dtype, jax.dtypes.prng_key) else x) for x in jax.tree.leaves(nnx.state(model))]

    for wd, task in ((out / "stage1" / "obj_000002", "heatmap"), (out / "grouping", "grouping"),
                     (out / "corrnet" / "obj_000002", "corrnet")):
        model, step, cfg = runs.restore_params(wd, task=task)
        full, full_step = restore_model(wd)
        assert step == full_step == runs.latest_step(wd) and cfg == runs.read_config(wd)
        a, b = leaves(model), leaves(full)
        assert len(a) == len(b) > 0
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True)), wd
    old = tmp_path / "corrnet_old"
    shutil.copytree(out / "corrnet" / "obj_000002", old)
    cfg = json.loads((old / "config.json").read_text())
    assert cfg["corrnet"].pop("pool") == hypotheses.PoolSpec().as_dict()  # recorded
    cfg["corrnet"]["top_per_channel"] = False
    (old / "config.json").write_text(json.dumps(cfg))
    assert runs.restore_params(old, task="corrnet").model.config.top_per_channel is False
    cfg["corrnet"].pop("top_per_channel")  # from before the key: the ranking it had then
    (old / "config.json").write_text(json.dumps(cfg))
    saving = old / "checkpoints" / "99999.orbax-checkpoint-tmp-1"  # another process's save
    saving.mkdir()
    model, _, _ = runs.restore_params(old, task="corrnet")
    assert model.config.top_per_channel is True
    assert saving.is_dir()  # a reader leaves it alone
    assert hypotheses.PoolSpec.of_run(cfg["corrnet"]) == hypotheses.PoolSpec()


def test_the_estimator_refuses_a_pool_its_corrnets_were_not_trained_on(demo_run):
    from hmapjax.pipeline.backend import BackendConfig
    from hmapjax.pipeline.estimator import Estimator

    out, _ = demo_run
    est = Estimator.from_run(out)
    assert est.config.pool == BackendConfig().pool  # the runs' recorded pool, the default
    with pytest.raises(ValueError, match=r"corrnet(_nocc)?/obj_000002: a CorrNet trained on "
                                         r"pools of R = 10 px, N_ch = 60"):
        Estimator.from_run(out, config=BackendConfig(n_per_channel=30))


def test_an_exported_run_reads_like_its_source_and_refuses_damaged_files(demo_run, lmo_tiny,
                                                                         tmp_path, capsys,
                                                                         monkeypatch):
    """zoo.export_stages + zoo.finish on the quick demo run: float16 parameters equal to the
    run's float32 ones rounded (nothing else changed), the same stages found, the verify
    windows' numbers recorded, `hmapjax eval` on it writing beside, not into, it; a
    byte flipped in params.npz or config.json, a file
    missing or one added is refused with the file's name (runs.restore_params,
    find_stages, zoo.check_hashes, `hmapjax zoo verify`)."""
    import jax
    from flax import nnx

    from hmapjax import runs, zoo
    from hmapjax.pipeline.estimator import Estimator

    out, _ = demo_run
    dest = tmp_path / "zoo" / "quick"
    stages = zoo.export_stages(out, dest, log=lambda *a: None, relative_to=out,
                               models_info=Path(lmo_tiny) / "models" / "models_info.json")
    assert sorted(stages) == ["corrnet/obj_000002", "corrnet_nocc/obj_000002", "grouping",
                              "stage1/obj_000002"]
    spec = {"dataset": {"preset": "lmo-tiny", "seed": 3}, "split": "val",
            "methods": ["deephmap", "deephmappp"], "max_windows": 2}
    zoo.finish(dest, {"stages": stages}, spec, lmo_tiny)
    for rel, entry in stages.items():
        a, step, cfg = runs.restore_params(out / rel)
        b, step_b, cfg_b = runs.restore_params(dest / rel)
        assert step == step_b == entry["step"] == runs.latest_step(dest / rel)
        assert json.loads(json.dumps(cfg).replace(f"{out.resolve()}/", "")) == cfg_b
        _, pa, ra = nnx.split(a, nnx.Param, ...)
        _, pb, rb = nnx.split(b, nnx.Param, ...)
        for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb), strict=True):
            x = np.asarray(x)
            want = x.astype(np.float16).astype(x.dtype) if x.dtype.kind == "f" else x
            np.testing.assert_array_equal(np.asarray(y), want)
        for x, y in zip(jax.tree.leaves(ra), jax.tree.leaves(rb), strict=True):
            np.testing.assert_array_equal(np.asarray(y), np.asarray(x))  # kept as they are
    assert runs.find_stages(dest)["stage1"] == {2: dest / "stage1" / "obj_000002"}
    assert zoo.check_hashes(dest) == []  # (zoo.verify's re-scoring: tests/test_zoo.py)
    want = zoo.read_manifest(dest)["verify"]["numbers"]
    assert set(want) == {"2"} and len(want["2"]["proj2d_px"]["deephmappp"]) == 2
    monkeypatch.chdir(tmp_path)  # `hmapjax eval` on it writes runs/eval/NAME/, not into it
    with pytest.warns(UserWarning, match=r"objects \[1, 3, 4, 5\] have no stage-1 model"):
        assert cli.main(["eval", "--run", str(dest), "--dataset", str(lmo_tiny), "--split",
                         "val", "--methods", "deephmappp", "--max-windows", "1",
                         "--no-timings", "--quiet"]) == 0
    assert len(list((tmp_path / "runs" / "eval" / "quick").glob("*-val/results.csv"))) == 1
    assert zoo.check_hashes(dest) == []
    # one stage added (replaced) alone: its entry and the hashes rewritten, the rest kept
    before = zoo.read_manifest(dest)
    zoo.add_stage(dest, out / "grouping", "grouping", lambda rel, wd: {"train_s": 1.5},
                  log=lambda *a: None, relative_to=out, info={"note": "added"})
    after = zoo.read_manifest(dest)
    assert zoo.check_hashes(dest) == [] and after["note"] == "added"
    assert after["stages"]["grouping"]["train_s"] == 1.5
    assert after["verify"] == before["verify"] and sorted(after["stages"]) == sorted(stages)
    assert {k: v for k, v in after["files"].items() if not k.startswith("grouping/")} == {
        k: v for k, v in before["files"].items() if not k.startswith("grouping/")}

    params = dest / "stage1" / "obj_000002" / runs.PARAMS
    good = params.read_bytes()
    params.write_bytes(good[:100] + bytes([good[100] ^ 1]) + good[101:])
    with pytest.raises(runs.RunError, match=r"stage1/obj_000002/params\.npz is damaged"):
        runs.restore_params(dest / "stage1" / "obj_000002")
    assert zoo.check_hashes(dest) == [f"{params}: damaged (its sha256 differs from the "
                                      "manifest's)"]
    assert cli.main(["zoo", "verify", str(dest)]) == 1
    assert f"{params}: damaged" in capsys.readouterr().out
    with pytest.raises(zoo.ZooError, match=r"nothing added.*params\.npz: damaged"):
        zoo.add_stage(dest, out / "grouping", "grouping", log=lambda *a: None)
    params.write_bytes(good)
    info = dest / "models_info.json"  # shipped with the run: from_run reads it, checked
    def boxes(mi):
        return {o: (v.mins.tolist(), v.sizes.tolist(), v.diameter) for o, v in mi.items()}

    assert boxes(Estimator.from_run(dest).models_info) == boxes(bop.load_models_info(info))
    info.write_text(info.read_text() + " ")
    with pytest.raises(runs.RunError, match=r"models_info\.json is damaged"):
        Estimator.from_run(dest)
    config = dest / "grouping" / runs.CONFIG
    config.write_text(config.read_text().replace('"steps"', '"steps" ', 1))
    with pytest.raises(runs.RunError, match=r"grouping/config\.json is damaged"):
        runs.find_stages(dest)
    config.unlink()
    (dest / "extra.txt").write_text("x")
    assert sorted(zoo.check_hashes(dest)) == sorted([
        f"{info}: damaged (its sha256 differs from the manifest's)",
        f"{config}: missing (listed in the manifest)",
        f"{dest / 'extra.txt'}: not listed in the manifest"])


def test_predict_writes_poses_csv_and_overlays_and_names_bad_input(demo_run, lmo_tiny, tmp_path,
                                                                   capsys):
    """`hmapjax predict` on a folder of the fixture's test frames with their GT boxes: per
    frame the pose Estimator.predict gives for the same box (batch 1: the same draws), a
    BOP CSV row per valid pose, an overlay per frame; and each bad input refused with rc 2
    and the file or value named."""
    from hmapjax.pipeline.estimator import Estimator

    run, _ = demo_run
    sdir = bop.scene_path(lmo_tiny, "test", 2)
    scene = bop.load_scene(sdir)
    ids = sorted(scene.images)[:2]
    frames = tmp_path / "frames"
    frames.mkdir()
    boxes = {}
    for i in ids:
        shutil.copy(bop.find_rgb(sdir, i), frames / f"f{i:03d}.png")
        g = next(g for g in scene.images[i].gts if g.obj_id == 2)
        boxes[f"f{i:03d}"] = {"2": [float(x) for x in g.info.bbox_obj]}
    K = scene.images[ids[0]].K
    (tmp_path / "K.json").write_text(json.dumps({"K": np.asarray(K).tolist()}))
    (tmp_path / "boxes.json").write_text(json.dumps(boxes))
    out = tmp_path / "out"
    base = ["predict", "--run", str(run), "--obj-ids", "2", "--quiet", "--out", str(out)]
    assert cli.main(base + ["--K", str(tmp_path / "K.json"), "--images", str(frames),
                            "--boxes", str(tmp_path / "boxes.json"), "--batch", "1"]) == 0
    recs = json.loads((out / "poses.json").read_text())["frames"]
    assert [r["frame"] for r in recs] == [f"f{i:03d}" for i in ids]
    est = Estimator.from_run(run)
    for r, i in zip(recs, ids, strict=True):
        want = est.predict(bop.load_image(sdir, i), K, [2], methods=["deephmappp"],
                           boxes={2: np.asarray(boxes[f"f{i:03d}"]["2"])})[2]["deephmappp"]
        got = r["objects"]["2"]["deephmappp"]
        assert got["valid"] == want["valid"]
        np.testing.assert_allclose(got["R"], want["R"], atol=1e-6)
        np.testing.assert_allclose(got["t"], want["t"], atol=1e-3)
        assert cv2.imread(str(out / "overlays" / f"f{i:03d}.png")).shape == (480, 640, 3)
    rows = bop.read_results_csv(out / "deephmappp_predict.csv")
    assert len(rows) == sum(r["objects"]["2"]["deephmappp"]["valid"] for r in recs)

    (tmp_path / "bad.png").write_bytes(b"not a png")
    (tmp_path / "K23.json").write_text(json.dumps([[1, 0, 0], [0, 1, 0]]))
    (tmp_path / "cam.json").write_text(json.dumps({"fx": 572.4, "fy": 573.6, "cx": 160.0,
                                                   "cy": 120.0, "width": 320, "height": 240}))
    (tmp_path / "badboxes.json").write_text(json.dumps({"*": {"2": [1, 2, 3]}}))
    img = ["--images", str(frames)]
    for args, msg in (
            (["--K", str(tmp_path / "K.json"), "--image", str(tmp_path / "bad.png")],
             f"{tmp_path / 'bad.png'}: not a readable image"),
            (["--K", str(tmp_path / "K23.json")] + img, "K23.json: K must be 3x3"),
            (["--camera", str(tmp_path / "cam.json")] + img,
             "frame f000: 640 x 480 px, but " + str(tmp_path / "cam.json") + " is for 320 x 240"),
            (["--K", str(tmp_path / "K.json"), "--obj-ids", "7"] + img,
             "objects [7] have no stage-1 model"),
            (["--K", str(tmp_path / "K.json"), "--boxes", str(tmp_path / "badboxes.json")] + img,
             "badboxes.json: frame '*', object '2'")):
        capsys.readouterr()
        assert cli.main(base + args) == 2, args
        assert msg in capsys.readouterr().err, (args, msg)


def test_demo_on_user_meshes_checks_the_object_id(tmp_path, capsys):
    """make demo MODELS=DIR OBJ=N: the object must be one lmo-tiny places (the first five
    models by id), named in the error with the ids it could take; nothing is written."""
    from hmapjax.bop.types import ModelInfo
    from hmapjax.bop.write import write_models_info

    demo = _demo_module()
    models = tmp_path / "mine" / "models"
    models.mkdir(parents=True)
    write_models_info(models / "models_info.json", {
        i: ModelInfo(obj_id=i, mins=np.full(3, -20.0), sizes=np.full(3, 40.0), diameter=69.3)
        for i in (3, 7, 9, 11, 12, 20)})
    assert demo.demo_object(None, None) == demo.OBJ_ID
    assert demo.demo_object(models, None) == 3
    assert demo.demo_object(models, 12) == 12
    with pytest.raises(demo.DemoError, match=r"--obj-id 20: .*first 5 models.*3, 7, 9, 11, 12$"):
        demo.demo_object(models, 20)
    assert demo.main(["--models", str(models), "--obj-id", "6"]) == 2
    assert "--obj-id 6" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists() and sorted(p.name for p in models.iterdir()) == [
        "models_info.json"]
