"""Tests for models.grouping (projection grouping PG-x-y, sec. 3.2, eq. 1-3, fig. 2) and the
grouping task in the train loop (train/grouping_task.py, experiments/pg.py).

Shapes are tiny and shared (S = 32 px maps, w = 8 cells, 16-64 units) so each jitted
function compiles once; parameter counts of the paper-size configs use nnx.eval_shape
(no arrays)."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from hmapjax.data.heatmaps import corner_heatmaps
from hmapjax.models import grouping as g
from hmapjax.models.hourglass import count_params as state_params

S, W = 32, 8
EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
sys.path.insert(0, str(EXPERIMENTS))  # `import pg`, as test_heatmap_task imports heatmap


def cfg(name, **kw):
    return g.parse_pg_name(name, **{"heatmap_size": S, "grid_size": W, **kw})


def abstract_params(config):
    return state_params(nnx.eval_shape(lambda: g.Grouping(config, rngs=nnx.Rngs(0))))


# -- architecture (fig. 2) -----------------------------------------------------------------

@pytest.mark.parametrize("case,name", [("a", "PG-1-16 w/o SC"), ("b", "PG-2-16 w/o SC"),
                                       ("c", "PG-1-16"), ("d", "PG-2-16"),
                                       ("d+D", "PG-2-16+D")])
def test_fig2_cases_build_and_count(case, name):
    c = cfg(name)
    assert c.layers == (2 if case.startswith(("b", "d")) else 1)
    assert c.shortcut == (case in ("c", "d", "d+D"))
    assert abstract_params(c) == g.count_params(c)
    stn = cfg(name, learn_stn=True)
    assert abstract_params(stn) == g.count_params(c) + 6


def test_param_counts_by_hand():
    # PG-1-64 on an 8x8 grid: N = 8*8*8 = 512; 512*64 + 64 (hidden) + 64*512 + 512 (output)
    assert g.count_params(cfg("PG-1-64")) == 66_112 == abstract_params(cfg("PG-1-64"))
    # the paper's best at w = 32: N = 8192; 8192*2048 + 2048 + 2048^2 + 2048 + 2048*8192 + 8192
    best = g.parse_pg_name("PG-2-2048+D")
    assert g.count_params(best) == 37_761_024 == abstract_params(best)


# -- names ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", [*g.PAPER_CONFIGS, "PG-3-17 w/o SC+D", "PG-1-64"])
def test_names_round_trip(name):
    c = g.parse_pg_name(name, grid_size=16, softmax="global")
    assert g.pg_name(c) == name
    assert g.parse_pg_name(g.pg_name(c), grid_size=16, softmax="global") == c


def test_paper_configs():
    assert len(g.PAPER_CONFIGS) == len(set(g.PAPER_CONFIGS)) == 16
    assert "PG-2-2048+D" in g.PAPER_CONFIGS and "PG-1-1024 w/o SC" in g.PAPER_CONFIGS
    best = g.parse_pg_name("PG-2-2048+D")
    assert (best.layers, best.units, best.dropout, best.shortcut) == (2, 2048, True, True)
    nosc = g.parse_pg_name("PG-2-1024 w/o SC+D")
    assert (nosc.layers, nosc.units, nosc.dropout, nosc.shortcut) == (2, 1024, True, False)


@pytest.mark.parametrize("name", ["PG-2-2048 +D", "PG-0-1024", "pg-2-2048", "PG-2",
                                  "PG-2-2048+D w/o SC", "PG-2-2048w/o SC", "", "PG-2-2048+D ",
                                  "PG-1-01024"])
def test_malformed_names_raise(name):
    with pytest.raises(ValueError, match="malformed PG name") as e:
        g.parse_pg_name(name)
    assert repr(name) in str(e.value) and "PG-<x>-<y>" in str(e.value)


def test_config_checks():
    with pytest.raises(ValueError, match="divide"):
        cfg("PG-1-16", grid_size=5)
    with pytest.raises(ValueError, match="softmax"):
        cfg("PG-1-16", softmax="pixel")
    with pytest.raises(ValueError, match="set by the PG name"):
        g.parse_pg_name("PG-1-16", shortcut=False)


# -- resampling ----------------------------------------------------------------------------

_resample = jax.jit(g.resample, static_argnums=1)


@pytest.mark.parametrize("uv", [(5.3, 20.9), (16.0, 16.0), (1.5, 29.2), (27.7, 3.4)])
def test_resample_keeps_the_peak(uv):
    h = corner_heatmaps(jnp.full((8, 2), jnp.asarray(uv, jnp.float32)), S, 2.0)["heatmaps"]
    r = _resample(h, W, None)
    assert r.shape == (W, W, 8)
    flat = np.asarray(r[..., 0]).ravel()
    cell = np.asarray([flat.argmax() % W, flat.argmax() // W], np.float32)
    back = np.asarray(g.cell_to_window(cell, S, W))
    assert np.all(np.abs(back - np.asarray(uv)) <= 0.5 * S / W)  # within half a cell
    # the identity theta's bilinear path is the exact average pool
    np.testing.assert_allclose(_resample(h, W, g.identity_theta()), r, atol=1e-6)
    np.testing.assert_allclose(r.mean(), h.mean(), rtol=1e-5)  # area-preserving


def test_resample_theta_and_cell_to_window_agree():
    # zoom into the window's top-left quarter: a peak there fills more cells, and the
    # argmax cell maps back (through the same theta) to within a cell of the peak
    theta = jnp.asarray([[0.5, 0.0, -0.5], [0.0, 0.5, -0.5]], jnp.float32)
    uv = jnp.asarray([10.2, 6.7], jnp.float32)
    h = corner_heatmaps(jnp.broadcast_to(uv, (8, 2)), S, 2.0)["heatmaps"]
    r = np.asarray(_resample(h, W, theta))[..., 0]
    i = r.argmax()
    cell = jnp.asarray([i % W, i // W], jnp.float32)
    back = np.asarray(g.cell_to_window(cell, S, W, theta))
    assert np.all(np.abs(back - np.asarray(uv)) <= S / W)
    # a shift of one output cell's normalised width (2 / W) moves the content by one cell
    shift = g.identity_theta().at[0, 2].set(2.0 / W)
    moved = np.asarray(_resample(h, W, shift))
    np.testing.assert_allclose(moved[:, :-1], np.asarray(_resample(h, W, None))[:, 1:],
                               atol=1e-6)
    assert np.all(moved[:, -1] == 0)  # zero padding outside
    # per-sample thetas broadcast against the batch
    hb = jnp.stack([h, h])
    rb = _resample(hb, W, jnp.stack([g.identity_theta(), shift]))
    np.testing.assert_allclose(rb[1], moved, atol=1e-6)


# -- eq. 2: the shortcut -------------------------------------------------------------------

def _zero_output(state):
    return jax.tree.map_with_path(
        lambda p, x: jnp.zeros_like(x) if "out" in jax.tree_util.keystr(p) else x, state)


def np_state(config, seed=0, scale=0.05):
    """(graphdef, state) with numpy-random Params (no jax.random, no eager init ops: the
    tests stay quick); theta, if any, at identity as Grouping initialises it."""
    gd, st = nnx.split(nnx.eval_shape(lambda: g.Grouping(config, rngs=nnx.Rngs(0))))
    rng = np.random.default_rng(seed)

    def fill(path, x):
        if "theta" in jax.tree_util.keystr(path):
            return g.identity_theta()
        return jnp.asarray(scale * rng.standard_normal(x.shape), x.dtype)

    return gd, jax.tree.map_with_path(fill, st)


@pytest.fixture(scope="module")
def sim_batch():
    """8 windows of numpy-made merged maps: the GT Gaussian (amplitude 0.6-1) plus one
    distractor per channel at another corner, as the simulator makes them (it has its own
    tests in test_heatmap_sim.py)."""
    rng = np.random.default_rng(3)
    uv = rng.uniform(2, S - 3, (8, 8, 2)).astype(np.float32)
    t = corner_heatmaps(jnp.asarray(uv), S, 2.0)
    other = np.roll(np.asarray(t["heatmaps"]), 1, axis=-1)  # channel i lights at corner i-1
    amp = rng.uniform(0.6, 1.0, (8, 1, 1, 8)).astype(np.float32)
    h = np.clip(amp * np.asarray(t["heatmaps"]) + 0.8 * other, 0, 1)
    return {"heatmaps": jnp.asarray(h), "uv": jnp.asarray(uv), "inside": t["inside"],
            "target": t["heatmaps"]}


def test_shortcut_is_eq2(sim_batch):
    h = sim_batch["heatmaps"]
    gd_sc, st = np_state(cfg("PG-2-16"))
    gd_plain, _ = np_state(cfg("PG-2-16 w/o SC"))
    l = g.shortcut_term(_resample(h, W, None))
    # f = 0 (output layer zeroed): y = l with SC, 0 without
    y0, _ = g.apply(gd_sc, _zero_output(st), h)
    np.testing.assert_allclose(y0, l, atol=1e-6)
    np.testing.assert_allclose(g.apply(gd_plain, _zero_output(st), h)[0], 0.0, atol=0)
    # same weights: the two differ by exactly l (y = f(X) + l)
    y_sc, _ = g.apply(gd_sc, st, h)
    y_plain, _ = g.apply(gd_plain, st, h)
    np.testing.assert_allclose(y_sc - y_plain, l, atol=1e-5)
    # and softmax(l) is the resampled heatmap normalised: the start is the max baseline
    p = g.grouping_probs(y0)
    x = jnp.maximum(_resample(h, W, None), 0) + g.SHORTCUT_EPS
    np.testing.assert_allclose(p, x / x.sum((1, 2), keepdims=True), rtol=1e-4, atol=1e-7)


@pytest.fixture(scope="module")
def real_init():
    """The one real initialisation here: PG-2-16+D with a learned STN."""
    c = cfg("PG-2-16+D", learn_stn=True)
    return c, *g.init(c, jax.random.PRNGKey(0))


def test_init_matches_the_closed_form_and_starts_at_the_identity(real_init):
    c, gd, st = real_init
    N = W * W * 8
    assert state_params(st) == g.count_params(c) == N * 16 + 16 + 16 * 16 + 16 + 16 * N + N + 6
    np.testing.assert_array_equal(st["theta"][...], g.identity_theta())  # learned STN
    # the output layer starts small: f ~ 0, the logits start near the shortcut
    out = np.asarray(st["out"]["kernel"][...])
    hid = np.asarray(st["hidden"][1]["kernel"][...])
    assert out.std() < 0.2 * hid.std()


def test_dropout_needs_a_key_and_only_acts_in_training(real_init, sim_batch):
    h = sim_batch["heatmaps"]
    _, gd, st = real_init
    a, _ = g.apply(gd, st, h, False)
    b, _ = g.apply(gd, st, h, True, jax.random.PRNGKey(1))
    c, _ = g.apply(gd, st, h, True, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(b, c)  # the key decides the mask
    assert not np.allclose(a, b)
    with pytest.raises(ValueError, match="key"):
        nnx.merge(gd, st)(h, train=True)
    with pytest.raises(ValueError, match="should be"):
        nnx.merge(gd, st)(h[:, :16], train=False)


# -- eq. 3: softmax and loss ---------------------------------------------------------------

def test_softmax_variants_sum_to_one():
    logits = jnp.asarray(3.0 * np.random.default_rng(0).standard_normal((3, W, W, 8)),
                         jnp.float32)
    pc = g.grouping_probs(logits, "channel")
    np.testing.assert_allclose(pc.sum(axis=(1, 2)), 1.0, rtol=1e-5)
    pg = g.grouping_probs(logits, "global")
    np.testing.assert_allclose(pg.sum(axis=(1, 2, 3)), 1.0, rtol=1e-5)
    assert np.ptp(np.asarray(pg.sum(axis=(1, 2)))) > 1e-3  # channels compete for mass
    with pytest.raises(ValueError, match="softmax"):
        g.grouping_probs(logits, "pixel")


@pytest.mark.parametrize("softmax", g.SOFTMAXES)
def test_loss_masks_channels_and_is_minimal_at_the_target(softmax, sim_batch):
    t, inside = sim_batch["target"], np.ones((8, 8), bool)
    rng = np.random.default_rng(1)
    logits = rng.standard_normal((8, W, W, 8)).astype(np.float32)
    vg = jax.jit(jax.value_and_grad(g.grouping_loss), static_argnums=3)  # one compile

    def loss(lo, mask):
        return float(vg(jnp.asarray(lo), t, jnp.asarray(mask), softmax)[0])

    base = loss(logits, inside)
    assert np.isfinite(base) and base > 0
    assert loss(logits, np.zeros((8, 8), bool)) == 0.0
    none = inside.copy()
    none[0] = False  # window 0: every corner outside the window
    _, grads = vg(jnp.asarray(logits), t, jnp.asarray(none), softmax)
    assert np.all(np.isfinite(grads)) and np.all(grads[0] == 0)
    # a masked channel's logits do not matter
    mask = inside.copy()
    mask[:, 3] = False
    bumped = logits.copy()
    bumped[..., 3] += 5 * rng.standard_normal((8, W, W)).astype(np.float32)
    np.testing.assert_allclose(loss(bumped, mask), loss(logits, mask), rtol=1e-6)
    # Gibbs: the CE is smallest at logits = log(target) (the normalised resampled target)
    best = np.log(np.maximum(np.asarray(_resample(t, W, None)), 0) + 1e-30)
    assert loss(best, inside) < base


@pytest.fixture(scope="module")
def small_train_step():
    gd, st = np_state(cfg("PG-1-64"), scale=0.02)
    tx = optax.adam(3e-3)

    @jax.jit
    def step(st, opt, batch):
        def f(s):
            logits, _ = g.apply(gd, s, batch["heatmaps"])
            return g.grouping_loss(logits, batch["target"], batch["inside"])

        loss, grads = jax.value_and_grad(f)(st)
        with jax.numpy_dtype_promotion("standard"):  # optax's int step counts
            upd, opt = tx.update(grads, opt, st)
        return optax.apply_updates(st, upd), opt, loss

    return st, tx, step


def test_loss_decreases_on_a_fixed_batch(small_train_step, sim_batch):
    st, tx, step = small_train_step
    opt = tx.init(st)
    losses = []
    for _ in range(30):
        st, opt, loss = step(st, opt, sim_batch)
        losses.append(float(loss))
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses


# -- selection -----------------------------------------------------------------------------

def _blob(u, v, amp, sigma=1.5):
    y, x = np.mgrid[:S, :S].astype(np.float32)
    return amp * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma**2))


def _one_hot(cells):
    p = np.full((W, W, 8), 1e-6, np.float32)
    for c, (i, j) in enumerate(cells):
        p[j, i, c] = 1.0
    return jnp.asarray(p / p.sum((0, 1), keepdims=True))


def test_select_peaks_snaps_to_the_chosen_local_max():
    h = np.zeros((S, S, 8), np.float32)
    h[..., 0] = _blob(5, 5, 1.0) + _blob(22.3, 17.6, 0.6)  # distractor beats the true peak
    h[..., 1] = 0.0  # blank: no local max at all
    h[..., 2] = _blob(28, 28, 0.9)  # a peak far from where the PG points
    for c in range(3, 8):
        h[..., c] = _blob(3 + 3 * c, 10, 0.8)
    cell = lambda uv: (int((uv[0] + 0.5) * W / S), int((uv[1] + 0.5) * W / S))  # noqa: E731
    cells = [cell((22.3, 17.6)), (1, 1), (0, 7)] + [cell((3 + 3 * c, 10)) for c in range(3, 8)]
    # a batch of two identical windows: one compile serves every check below
    hb, pb = jnp.stack([h, h]), jnp.stack([_one_hot(cells)] * 2)
    out = g.select_peaks(pb, hb)
    uv, valid, score = (np.asarray(out[k][0]) for k in ("uv", "valid", "score"))
    np.testing.assert_allclose(uv[0], (22.3, 17.6), atol=0.05)  # snapped, sub-pixel
    assert valid[0] and abs(score[0] - h[18, 22, 0]) < 1e-6
    mapped = np.asarray(g.cell_to_window(jnp.asarray(cells, jnp.float32), S, W))
    np.testing.assert_allclose(uv[1:3], mapped[1:3])  # nothing to snap to: the mapped point
    assert not valid[1] and not valid[2]
    np.testing.assert_allclose(uv[3:], [(3 + 3 * c, 10) for c in range(3, 8)], atol=0.05)
    assert valid[3:].all()
    mx = g.max_select(hb)
    np.testing.assert_allclose(mx["uv"][0, 0], (5, 5))  # eq. 1 takes the distractor
    assert bool(mx["valid"][0, 0]) and not bool(mx["valid"][0, 1])
    assert set(out) == set(mx) == {"uv", "valid", "score"}
    # vmapped over the batch it agrees; new values of traced arguments do not recompile
    vm = jax.vmap(lambda p, x: g.select_peaks(p, x))(pb, hb)
    np.testing.assert_allclose(vm["uv"][1], uv)
    g.select_peaks(pb, hb, threshold=0.2)
    n0 = g.select_peaks._cache_size()
    g.select_peaks(pb, hb, threshold=0.3)
    assert g.select_peaks._cache_size() == n0


# -- the task in the loop ------------------------------------------------------------------

@pytest.mark.slow  # ~10 s; the fast suite trains the grouping task in tests/test_pipeline.py
def test_grouping_task_trains_in_the_loop(tmp_path):
    from hmapjax.train import load_config, train

    c = load_config(f"{EXPERIMENTS}/pg.py:test")
    assert c.task == "grouping" and c.steps == 6
    result = train(c, tmp_path)
    lines = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    losses = [x["loss"] for x in lines if "loss" in x]
    assert losses and all(np.isfinite(losses))
    ev = [x["eval"] for x in lines if "eval" in x][-1]
    assert {"fps_max", "fps_pg", "simulated"} <= set(ev) and ev["simulated"] == 1.0
    assert all(0.0 <= ev[k] <= 100.0 for k in ("fps_max", "fps_pg"))
    assert (tmp_path / "checkpoints").is_dir()
    assert result.traces == 1 and result.best_step is not None  # one compile; ranked by fps_pg


def test_pg_experiment_args():
    import pg

    from hmapjax.train.config import ConfigError

    assert pg.get_config(None).grouping.name == "PG-2-2048+D"
    assert pg.get_config("PG-1-1024 w/o SC").grouping.name == "PG-1-1024 w/o SC"
    with pytest.raises(ConfigError, match="PG-<x>-<y>"):
        pg.get_config("PG-2-huge")
    from hmapjax.train import load_config

    with pytest.raises(ConfigError, match="'PG-2-huge'"):
        load_config(f"{EXPERIMENTS}/pg.py:PG-2-huge")
    names = [s["grouping.name"] for s in pg.sweep()]
    assert names == list(g.PAPER_CONFIGS)


def test_a_briefly_trained_pg_selects_fewer_false_projections_than_max(tmp_path):
    """Issue 16's pinned value: a PG-1-128 on 32 px simulated maps, 120 Adam steps (~10 s),
    on 512 held-out simulated windows (the task's fixed evaluation key, never a training
    key): max picks a distractor or a blanked channel's noise in ~19 of 100 channels (the
    simulator's rate), the PG's snapped selections less than 60% of that (measured 7.8 vs
    19.4) and the back-end's (an unsnapped channel at its global max) less than 70% (11.8:
    blanked channels then get max's noise back)."""
    from hmapjax.train import load_config, train

    c = load_config(f"{EXPERIMENTS}/pg.py:test", [
        "--config.steps=120", "--config.eval_every=120", "--config.ckpt_every=120",
        "--config.grouping.eval_size=512", "--config.batch_size=32",
        "--config.grouping.name=PG-1-128"])
    train(c, tmp_path)
    ev = [json.loads(x)["eval"] for x in (tmp_path / "log.jsonl").read_text().splitlines()
          if '"eval"' in x][-1]
    assert ev["simulated"] == 1.0 and ev["channels"] > 3000  # 512 windows x 8, less occluded
    assert 15.0 < ev["fps_max"] < 25.0
    assert ev["fps_pg_snapped"] < 0.6 * ev["fps_max"]
    assert ev["fps_pg_snapped"] <= ev["fps_pg"] < 0.7 * ev["fps_max"]
