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
    assert set(ev) == {"test/peak_err_px", "test/max_pnp_proj2d_5px", "test/max_pnp_add_0.1d",
                       "test/ransac_proj2d_5px", "test/ransac_add_0.1d"}
    assert all(0.0 <= ev[k] <= 1.0 for k in ev if k != "test/peak_err_px")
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
    t = corner_heatmaps(b["uv"], task.net.heatmap_size, c.heatmap.sigma)
    perfect = jnp.where(b["keep"][:, None, None, None], t["heatmaps"], 0.0)
    assert float(heatmap_loss(perfect, t["heatmaps"], b["keep"], t["inside"])) == 0.0
