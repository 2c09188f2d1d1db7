"""The projection-grouping data: the merged-heatmap simulator (data.heatmap_sim; its
statistics match its knobs) and the heatmap cache (data.heatmap_cache; round trip, atomic
manifest, errors that name the file), plus the grouping task's cache source.

One simulator shape (B = 64 windows of 32 px) so it compiles once per config."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmapjax.data import heatmap_cache as hc
from hmapjax.data.heatmap_sim import SimConfig, random_corner_uv, simulate_heatmaps

B, S = 64, 32


@pytest.fixture(scope="module")
def uv():
    return random_corner_uv(jax.random.PRNGKey(0), B, S)


def test_random_corner_uv_is_a_window_around_the_box(uv):
    uv = np.asarray(uv)
    assert uv.shape == (B, 8, 2) and np.all(np.isfinite(uv))
    assert np.all((uv >= -0.5) & (uv < S - 0.5))  # scales >= 1.1: every corner inside
    # the window's side is U(1.1, 1.6) x the corners' bbox's larger side
    span = (uv.max(1) - uv.min(1)).max(-1)
    assert np.all((span >= S / 1.6 - 1e-3) & (span <= S / 1.1 + 1e-3))
    centre = 0.5 * (uv.max(1) + uv.min(1))
    np.testing.assert_allclose(centre, (S - 1) / 2, atol=1e-3)
    assert np.std(uv[:, 0] - centre, axis=0).min() > 1.0  # views vary


def test_simulator_statistics_match_the_knobs(uv):
    c = SimConfig(blank_prob=0.25, corner_distractors=3, random_distractors=2,
                  distractor_prob=0.4)
    d = jax.device_get(simulate_heatmaps(jax.random.PRNGKey(1), uv, S, c))
    assert d["heatmaps"].shape == d["target"].shape == (B, S, S, 8)
    assert d["heatmaps"].min() >= 0 and d["heatmaps"].max() <= 1
    n = B * 8  # 512 channels: binomial std 0.019 for the blanked share
    assert abs(d["blanked"].mean() - 0.25) < 0.06
    assert abs(d["distractors"].mean() - 5 * 0.4) < 0.2  # std 1.1 / sqrt(512) = 0.05
    assert d["distractors"].min() >= 0 and d["distractors"].max() <= 5
    assert d["inside"].all() and n == d["inside"].size
    # targets are the GT Gaussians: max 1 at the corner's nearest pixel
    np.testing.assert_allclose(d["target"].max(axis=(1, 2)), 1.0, rtol=1e-6)


def _at(maps, uv):
    """maps (B,S,S,8) at each channel's own corner -> (B,8); and at every corner (B,8,8):
    [b, i, j] = channel i at corner j."""
    r = np.clip(np.round(uv).astype(int), 0, S - 1)
    b = np.arange(B)[:, None, None]
    every = maps[b, r[:, None, :, 1], r[:, None, :, 0], np.arange(8)[None, :, None]]
    return np.diagonal(every, axis1=1, axis2=2), every


def test_clean_blanked_and_confused_channels(uv):
    uvn = np.asarray(uv)
    # no distractors, no noise, no jitter: the peak of every unblanked channel is its
    # corner; a blanked channel is empty
    # (7 corner slots, 0 random ones in both configs here: one compile, the knobs traced)
    clean = SimConfig(blank_prob=0.5, corner_distractors=7, random_distractors=0,
                      distractor_prob=0.0, peak_jitter_px=0.0, amp_jitter=0.0, noise_std=0.0,
                      sigma=2.0)
    d = jax.device_get(simulate_heatmaps(jax.random.PRNGKey(2), uv, S, clean))
    own, _ = _at(d["heatmaps"], uvn)
    blank = d["blanked"]
    assert 0.3 < blank.mean() < 0.7
    assert np.all(own[~blank] > 0.85)  # amplitude 1 at <= 0.71 px from the corner
    assert np.all(d["heatmaps"].max(axis=(1, 2))[blank] == 0.0)
    # every other corner's projection lit in every channel: the stage-1 confusion
    confused = SimConfig(blank_prob=0.0, corner_distractors=7, random_distractors=0,
                         distractor_prob=1.0, distractor_amplitude=(1.0, 1.0),
                         distractor_jitter_px=0.0, peak_jitter_px=0.0, amp_jitter=0.0,
                         noise_std=0.0, sigma=2.0)
    d = jax.device_get(simulate_heatmaps(jax.random.PRNGKey(3), uv, S, confused))
    assert np.all(d["distractors"] == 7)
    _, every = _at(d["heatmaps"], uvn)
    assert np.all(every > 0.85)
    n0 = simulate_heatmaps._cache_size()
    simulate_heatmaps(jax.random.PRNGKey(4), uv, S, SimConfig(
        blank_prob=0.3, corner_distractors=7, random_distractors=0, sigma=3.0))
    assert simulate_heatmaps._cache_size() == n0  # float knobs are traced
    with pytest.raises(ValueError, match="blank_prob"):
        SimConfig(blank_prob=1.5)


# -- the cache -----------------------------------------------------------------------------

META = {"workdir": "runs/stage1-x", "step": 1200, "dataset": "runs/data/lmo", "split": "test",
        "obj_id": 2}


def _chunk(rng, n, s=8):
    return {"heatmaps": rng.uniform(-0.1, 1.1, (n, s, s, 8)).astype(np.float32),
            "uv": rng.uniform(0, s, (n, 8, 2)).astype(np.float32),
            "inside": rng.uniform(size=(n, 8)) > 0.1, "ids": np.arange(n)[:, None] + [0, 100]}


def test_cache_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    chunks = [_chunk(rng, 5), _chunk(rng, 5), _chunk(rng, 3)]
    hc.write_cache(tmp_path / "c", iter(chunks), META)
    files = sorted(p.name for p in (tmp_path / "c").iterdir())
    assert files == ["chunk_00000.npz", "chunk_00001.npz", "chunk_00002.npz", "manifest.json"]
    out = hc.read_cache(tmp_path / "c")
    m = out["meta"]
    assert m["shape"] == [8, 8, 8] and m["n"] == 13 and m["chunk_size"] == 5
    assert m["source"] == META
    assert out["heatmaps"].dtype == np.uint8 and out["heatmaps"].shape == (13, 8, 8, 8)
    want = np.clip(np.concatenate([c["heatmaps"] for c in chunks]), 0, 1)
    assert np.abs(hc.dequantise(out["heatmaps"]) - want).max() <= 0.5 / 255 + 1e-6
    for k in ("uv", "inside", "ids"):
        np.testing.assert_array_equal(out[k], np.concatenate([c[k] for c in chunks]))
    # rewriting with fewer chunks leaves no stale chunk behind
    hc.write_cache(tmp_path / "c", chunks[:1], META)
    assert hc.read_cache(tmp_path / "c")["meta"]["n"] == 5
    assert not (tmp_path / "c" / "chunk_00001.npz").exists()


def test_merge_caches_concatenates_in_order(tmp_path):
    rng = np.random.default_rng(3)
    a, b = [_chunk(rng, 4), _chunk(rng, 2)], [_chunk(rng, 3)]
    hc.write_cache(tmp_path / "a", a, META)
    hc.write_cache(tmp_path / "b", b, {**META, "obj_id": 5, "step": 7})
    hc.merge_caches([tmp_path / "a", tmp_path / "b"], tmp_path / "ab")
    out = hc.read_cache(tmp_path / "ab")
    assert out["meta"]["n"] == 9
    assert out["meta"]["source"]["obj_id"] == "2;5"
    assert [s["obj_id"] for s in out["meta"]["source"]["sources"]] == [2, 5]
    want = hc.quantise(np.concatenate([c["heatmaps"] for c in a + b]))
    np.testing.assert_array_equal(out["heatmaps"], want)
    np.testing.assert_array_equal(out["ids"], np.concatenate([c["ids"] for c in a + b]))
    with pytest.raises(hc.HeatmapCacheError, match="no manifest"):
        hc.merge_caches([tmp_path / "a", tmp_path / "missing"], tmp_path / "x")


def test_cache_errors_name_the_file(tmp_path):
    rng = np.random.default_rng(1)
    d = tmp_path / "c"
    with pytest.raises(hc.HeatmapCacheError, match="obj_id"):
        hc.write_cache(d, [_chunk(rng, 2)], {k: v for k, v in META.items() if k != "obj_id"})
    with pytest.raises(hc.HeatmapCacheError, match="chunk_00001.npz.*heatmaps are"):
        hc.write_cache(d, [_chunk(rng, 2), _chunk(rng, 2, s=16)], META)
    with pytest.raises(hc.HeatmapCacheError, match="no manifest"):  # the failed write left none
        hc.read_cache(d)
    bad = _chunk(rng, 2)
    bad["uv"] = bad["uv"][:, :4]
    with pytest.raises(hc.HeatmapCacheError, match=r"uv has shape \(2, 4, 2\)"):
        hc.write_cache(d, [bad], META)
    hc.write_cache(d, [_chunk(rng, 2), _chunk(rng, 2)], META)
    (d / "chunk_00001.npz").unlink()
    with pytest.raises(hc.HeatmapCacheError, match="chunk_00001.npz: chunk missing"):
        hc.read_cache(d)
    hc.write_cache(d, [_chunk(rng, 2)], META)
    m = json.loads((d / "manifest.json").read_text())
    m["chunks"][0]["n"] = 3
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(hc.HeatmapCacheError, match="chunk_00000.npz: 2 windows, the manifest"):
        hc.read_cache(d)


def test_grouping_task_reads_a_cache(tmp_path):
    import ml_collections

    from hmapjax.train.config import ConfigError
    from hmapjax.train.grouping_task import GroupingTask, grouping_defaults

    rng = np.random.default_rng(2)
    hc.write_cache(tmp_path / "c", [_chunk(rng, 10)], META)
    c = ml_collections.ConfigDict({"grouping": grouping_defaults(), "batch_size": 4})
    c.grouping.update(source="cache", cache=str(tmp_path / "c"), heatmap_size=8, grid_size=4,
                      name="PG-1-8", holdout=0.2)
    task = GroupingTask(c)
    task.prepare(c, tmp_path)
    assert task.train_set["uv"].shape == (8, 8, 2) and task.holdout["uv"].shape == (2, 8, 2)
    b = task.batch(c, jax.random.PRNGKey(0), jnp.int32(0))
    assert b["heatmaps"].dtype == jnp.float32 and b["heatmaps"].shape == (4, 8, 8, 8)
    train_h = hc.dequantise(np.asarray(task.train_set["heatmaps"]))
    for i in range(4):  # every window is one of the cache's training windows
        j = int(np.argmin(np.abs(np.asarray(task.train_set["uv"]) - np.asarray(b["uv"][i]))
                          .sum((1, 2))))
        np.testing.assert_allclose(b["heatmaps"][i], train_h[j], atol=1e-7)  # XLA: x * (1/255)
    c.grouping.heatmap_size = 16
    with pytest.raises(ConfigError, match="heatmap_size=8"):
        GroupingTask(c).prepare(c, tmp_path)
    # a second cache to score on: every window of the first trains, the second is held out
    hc.write_cache(tmp_path / "e", [_chunk(rng, 3)], META)
    c.grouping.update(heatmap_size=8, eval_cache=str(tmp_path / "e"))
    task = GroupingTask(c)
    task.prepare(c, tmp_path)
    assert task.train_set["uv"].shape == (10, 8, 2) and task.holdout["uv"].shape == (3, 8, 2)
    np.testing.assert_array_equal(task.holdout["uv"], hc.read_cache(tmp_path / "e")["uv"])
