"""The stage-1 task in the shared loop: `hmapjax train --config experiments/heatmap.py:test`
runs end to end on lmo-tiny (pool, patches, augmentation, loss, evaluation, checkpoint),
and its batches are what the task's docstring says."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmapjax import cli
from hmapjax.data.heatmaps import corner_heatmaps
from hmapjax.models.hourglass import heatmap_loss
from hmapjax.scales import at_size

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
sys.path.insert(0, str(EXPERIMENTS))


@pytest.mark.slow  # ~70 s: a full CLI run with its evaluation; the batch test stays fast
def test_heatmap_task_trains_evaluates_and_checkpoints(lmo_tiny, tmp_path):
    wd = tmp_path / "run"
    args = ["train", "--config", f"{EXPERIMENTS}/heatmap.py:test", "--workdir", str(wd),
            f"--config.heatmap.dataset={lmo_tiny}", "--config.heatmap.synth_preset=",
            "--config.heatmap.obj_id=3"]
    assert cli.main(args) == 0
    lines = [json.loads(x) for x in (wd / "log.jsonl").read_text().splitlines()]
    losses = [x["loss"] for x in lines if "loss" in x]
    assert losses and all(np.isfinite(losses))
    ev = [x["eval"] for x in lines if "eval" in x][-1]
    assert set(ev) == {"val/peak_err_px", "val/windows", "val/max_pnp_proj2d_5px",
                       "val/max_pnp_add_0.1d", "val/ransac_proj2d_5px",
                       "val/ransac_add_0.1d"}  # val, never test
    assert ev["val/windows"] >= 1
    assert all(0.0 <= ev[k] <= 1.0 for k in ev if k not in ("val/peak_err_px", "val/windows"))
    pools = list(wd.glob("crop_pool_obj3_64px_*.npz"))
    assert len(pools) == 1 and (wd / "checkpoints").is_dir()


def test_heatmap_batches_match_their_pool(lmo_tiny, tmp_path):
    import heatmap

    from hmapjax.train.heatmap_task import HeatmapTask

    c = heatmap.get_config("test")
    c.heatmap.dataset, c.heatmap.synth_preset, c.heatmap.obj_id = str(lmo_tiny), "", 3
    c.heatmap.augment = "none"
    c.heatmap.synthetic_fraction = 0.0  # cut crops only: rendered ones are test_crops' (and
    task = HeatmapTask(c)               # their renderer's compile costs ~40 s)
    task.prepare(c, tmp_path)
    b = jax.jit(lambda k: task.batch(c, k, jnp.int32(0)))(jax.random.PRNGKey(0))
    n, P = c.batch_size, task.net.patch_size
    assert b["patches"].shape == (n, P, P, 3) and b["offsets"].shape == (n, 2)
    images = np.asarray(task.pool["images"]) / 255.0
    uv = np.asarray(task.pool["uv"])
    for i in range(n):  # every patch is a slice of the pool window whose corners it carries
        w = int(np.argmin(np.abs(uv - np.asarray(b["uv"][i])).sum((1, 2))))
        r, col = np.asarray(b["offsets"][i])
        np.testing.assert_allclose(b["patches"][i], images[w, r:r + P, col:col + P], atol=1e-6)
    loss, _ = task.loss(task.init_model(c, nnx.Rngs(0)), b, None)
    assert np.isfinite(float(loss))
    # A perfect prediction of the kept patches' targets scores zero.
    t = corner_heatmaps(b["uv"], task.net.heatmap_size,
                        at_size(c.heatmap.sigma_at_128, task.net.heatmap_size))
    perfect = jnp.where(b["keep"][:, None, None, None], t["heatmaps"], 0.0)
    assert float(heatmap_loss(perfect, t["heatmaps"], b["keep"], t["inside"])) == 0.0


def test_canvas_loss_against_a_numpy_reference():
    # the fast recipe's loss: L2 (with the fg weight) between the net's 24 x 24 canvas maps
    # and Gaussians drawn at the corners' canvas pixels, zero for corners outside the
    # window or the canvas and for patches off the object; numpy by hand
    import heatmap

    from hmapjax.train.heatmap_task import HeatmapTask

    c = heatmap.get_config("fast")
    task = HeatmapTask(c)
    net = task.net
    assert (net.canvas, net.output_stride, net.output_size) == (96, 4, 24)
    rng = np.random.default_rng(0)
    B = 4
    offsets = rng.integers(0, net.heatmap_size - net.patch_size + 1, (B, 2)).astype(np.int32)
    uv = rng.uniform(-10, 70, (B, 8, 2)).astype(np.float32)  # some outside the window
    keep = np.array([True, True, False, True])
    pred = rng.normal(0, 0.1, (B, 24, 24, 8)).astype(np.float32)

    class Fake:  # the model: a fixed prediction
        def __call__(self, patches, offsets, train, scale=None, aux=False):
            return jnp.asarray(pred), {}

    # the recipe's targets: 4 px in its 64 px window (8 px at 128, scales.at_size)
    sigma = at_size(c.heatmap.sigma_at_128, 64)
    assert sigma == 4.0
    batch = {"patches": jnp.zeros((B, 32, 32, 3)), "offsets": jnp.asarray(offsets),
             "uv": jnp.asarray(uv), "keep": jnp.asarray(keep),
             "sigma": jnp.full((B,), sigma, jnp.float32)}
    loss, _ = task.loss(Fake(), batch, None)
    margin = (96 - 32) // 2
    want = 0.0
    grid = np.arange(24, dtype=np.float64)
    for i in range(B):
        origin = (offsets[i] - margin)[::-1]  # (u, v) of the canvas's top-left pixel
        t = np.zeros((24, 24, 8))
        for k in range(8):
            in_window = np.all((uv[i, k] >= -0.5) & (uv[i, k] < 63.5))
            q = (uv[i, k] - origin + 0.5) / 4 - 0.5  # canvas pixels at stride 4
            if keep[i] and in_window and np.all((q >= -0.5) & (q < 23.5)):
                gu = np.exp(-((grid - q[0]) ** 2) / (2 * (sigma / 4) ** 2))
                gv = np.exp(-((grid - q[1]) ** 2) / (2 * (sigma / 4) ** 2))
                t[..., k] = np.outer(gv / gv.max(), gu / gu.max())
        w = 1.0 + c.heatmap.fg_weight * t
        want += np.sum(w * (pred[i] - t) ** 2)
    np.testing.assert_allclose(float(loss), want / B, rtol=1e-4)


@pytest.mark.slow  # ~6 min: two short trainings on 2 cores
def test_fast_recipe_leaves_the_plateau_where_todays_does_not(lmo_tiny, tmp_path):
    # the same steps of both recipes on the same data: fast's median peak error on val
    # windows falls below 15 px (off the mean-heatmap plateau), today's stays above
    import heatmap

    from hmapjax.train import train

    steps = 1200
    err = {}
    for arg in ("fast", "demo-s5"):
        c = heatmap.get_config(arg)
        c.heatmap.dataset, c.heatmap.synth_preset, c.heatmap.obj_id = str(lmo_tiny), "", 2
        c.heatmap.pool_size, c.heatmap.eval_windows = 1024, 0
        c.steps, c.eval_every, c.ckpt_every, c.progress = steps, steps, steps, False
        res = train(c, tmp_path / arg)
        err[arg] = res.evals[-1]["eval"]["val/peak_err_px"]
    print("val median peak error after", steps, "steps:", err)
    assert err["fast"] < 15.0 < err["demo-s5"]


def test_curricula_ramp_linearly_to_their_end():
    # the sigma and crop-size curricula of the benchmark's candidates: linear from their
    # start at step 0 to the recipe's value at their last step, constant after
    from hmapjax.train.heatmap_task import _ramp

    got = [float(_ramp(jnp.int32(s), 100)) for s in (0, 25, 100, 500)]
    np.testing.assert_allclose(got, [1.0, 0.75, 0.0, 0.0])
    assert float(_ramp(jnp.int32(7), 0)) == 0.0


def test_window_jitter_spans_its_configured_range():
    """CropConfig's jitter, by its closed form: side / the tight square box's side is
    U(scale_jitter) and the centre moves U(-shift, shift) x side per axis."""
    from hmapjax.data.crops import CropConfig, _jittered_box

    cfg = CropConfig(scale_jitter=(1.2, 1.95), shift_jitter=0.12)
    bbox = jnp.array([100.0, 50.0, 40.0, 80.0])  # x, y, w, h: square side 80 about (120, 90)
    boxes = np.asarray(jax.vmap(lambda k: _jittered_box(k, bbox, cfg))(
        jax.random.split(jax.random.PRNGKey(0), 4000)))
    ratio = boxes[:, 2] / 80.0
    assert ratio.min() >= 1.2 - 1e-5 and ratio.max() <= 1.95 + 1e-5
    assert ratio.min() < 1.21 and ratio.max() > 1.94  # the whole range, not a part of it
    np.testing.assert_allclose(boxes[:, 2], boxes[:, 3])
    shift = (boxes[:, :2] + 0.5 * (boxes[:, 2:] - 1.0) - (bbox[:2] + 0.5 * (80.0 - 1.0)
                                                          + np.array([-20.0, 0.0]))) / boxes[:, 2:]
    assert np.abs(shift).max() <= 0.12 + 1e-5 and np.abs(shift).max() > 0.119


def test_wide_crops_and_init_from_a_trained_run(lmo_tiny, tmp_path):
    """heatmap.scale_jitter / shift_jitter reach the crop pool (its own cache file), and
    heatmap.init_from starts the net at that run's parameters; another net is refused."""
    import heatmap

    from hmapjax import runs
    from hmapjax.models.hourglass import Hourglass
    from hmapjax.train.heatmap_task import HeatmapTask, pool_file

    c = heatmap.get_config("test")
    src = tmp_path / "src"  # an exported run of the same net, other parameters than Rngs(0)'s
    source = Hourglass(HeatmapTask(c).net, rngs=nnx.Rngs(7))
    runs.export_model(source, 6, json.loads(c.to_json()), src, dtype="float32")
    assert pool_file(c.heatmap, 64).endswith("_seed0_canon.npz")  # the defaults' old name
    c.heatmap.cut_splits = ("train", "train_pbr")  # another pool: its own file
    assert pool_file(c.heatmap, 64).endswith("_seed0_canon_cut-train+train_pbr.npz")
    c.heatmap.cut_splits = ("train",)
    c.heatmap.dataset, c.heatmap.synth_preset, c.heatmap.obj_id = str(lmo_tiny), "", 3
    c.heatmap.synthetic_fraction = 0.0
    c.heatmap.scale_jitter, c.heatmap.shift_jitter = (1.2, 1.95), 0.12
    c.heatmap.init_from = str(src)
    task = HeatmapTask(c)
    task.prepare(c, tmp_path / "wide")
    assert [p.name for p in (tmp_path / "wide").glob("crop_pool_*.npz")] == [
        "crop_pool_obj3_64px_16_syn0_roll180_seed0_canon_scale1.2-1.95_shift0.12.npz"]
    got = jax.tree.leaves(nnx.state(task.init_model(c, nnx.Rngs(0)), nnx.Param))
    want = jax.tree.leaves(nnx.state(source, nnx.Param))
    fresh = jax.tree.leaves(nnx.state(Hourglass(task.net, rngs=nnx.Rngs(0)), nnx.Param))
    assert len(got) == len(want) > 0
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    assert sum(not np.array_equal(w, f) for w, f in zip(want, fresh, strict=True)) > len(want) // 3
    c.heatmap.model = "cpu"
    with pytest.raises(ValueError, match="init_from=.*src: its net is not this config's"):
        HeatmapTask(c).init_model(c, nnx.Rngs(0))


def test_init_from_a_training_workdir_under_the_train_loops_traces(tmp_path):
    """heatmap.init_from a workdir of orbax checkpoints (a run still training, not an
    export): the train loop builds the state under eval_shape and jit, where a checkpoint
    cannot be read into tracers; the state starts at the checkpoint's parameters."""
    import heatmap
    import optax

    from hmapjax.ckpt import Checkpoints
    from hmapjax.models.hourglass import Hourglass
    from hmapjax.runs import write_config
    from hmapjax.train.heatmap_task import HeatmapTask
    from hmapjax.train.loop import state_maker

    c = heatmap.get_config("test")
    source = Hourglass(HeatmapTask(c).net, rngs=nnx.Rngs(7))
    _, params, rest = nnx.split(source, nnx.Param, ...)
    src = tmp_path / "src"
    write_config(src, c.to_json())
    with Checkpoints(src / "checkpoints", keep=2) as ck:
        ck.save(40, {"step": np.int32(40), "params": params, "rest": rest})
    c.heatmap.init_from = str(src)
    task = HeatmapTask(c)
    graphdef, make_state = state_maker(task, c, optax.sgd(0.1))
    state = jax.jit(make_state)()
    got = jax.tree.leaves(state.params)
    want = jax.tree.leaves(params)
    fresh = jax.tree.leaves(nnx.state(Hourglass(task.net, rngs=nnx.Rngs(0)), nnx.Param))
    assert len(got) == len(want) > 0
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    assert sum(not np.array_equal(w, f) for w, f in zip(want, fresh, strict=True)) > len(want) // 3
