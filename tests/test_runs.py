"""runs.py, the run folder: config and log records read back as written, a log cut short by
a kill, steps from the folder names, and the pool spec a CorrNet run records, checked
against the back-end's (pipeline.estimator._pool_config). Restoring trained stages is in
tests/test_pipeline.py, on its demo run."""

import json

import pytest

from hmapjax import runs
from hmapjax.pipeline import backend as be
from hmapjax.pipeline import hypotheses
from hmapjax.pipeline.estimator import _pool_config


def _write_log(wd, lines, end="\n"):
    (wd / runs.LOG).write_text("\n".join(lines) + end)


def test_log_records_are_typed_and_a_line_cut_short_is_dropped(tmp_path):
    _write_log(tmp_path, [
        json.dumps({"step": 10, "loss": 0.5, "lr": 1e-3, "skipped": 0}),
        json.dumps({"step": 10, "eval": {"err_px": 3.25}}),
        json.dumps({"step": 20, "loss": None, "lr": 1e-3, "skipped": 2}),
        '{"step": 30, "lo'], end="")  # killed while writing
    recs = runs.read_log(tmp_path)
    assert recs == [runs.TrainRecord(10, {"loss": 0.5, "lr": 1e-3, "skipped": 0}),
                    runs.EvalRecord(10, {"err_px": 3.25}),
                    runs.TrainRecord(20, {"loss": None, "lr": 1e-3, "skipped": 2})]
    assert runs.last_eval(tmp_path) == {"err_px": 3.25}
    assert runs.read_log(tmp_path / "none") == [] and runs.last_eval(tmp_path / "none") == {}


def test_a_bad_line_inside_the_log_names_the_file_and_line(tmp_path):
    _write_log(tmp_path, [json.dumps({"step": 1, "loss": 1.0}), "garbage",
                          json.dumps({"step": 2, "loss": 0.5})])
    with pytest.raises(runs.RunError, match=r"log\.jsonl, line 2: not valid JSON"):
        runs.read_log(tmp_path)
    _write_log(tmp_path, [json.dumps({"loss": 1.0})])
    with pytest.raises(runs.RunError, match="line 1: a record needs an integer 'step'"):
        runs.read_log(tmp_path)


def test_cut_log_keeps_the_steps_up_to_the_resumed_one(tmp_path):
    _write_log(tmp_path, [json.dumps({"step": s, "loss": float(s)}) for s in (5, 10, 15)]
               + ['{"step": 20'], end="")
    runs.cut_log(tmp_path, 10)
    assert [r.step for r in runs.read_log(tmp_path)] == [5, 10]
    assert (tmp_path / runs.LOG).read_text().endswith("\n")
    runs.cut_log(tmp_path / "none", 3)  # no log: nothing to do, nothing written
    assert not (tmp_path / "none").exists()


def test_config_round_trips_and_bad_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a train workdir"):
        runs.read_config(tmp_path)
    runs.write_config(tmp_path, json.dumps({"task": "toy", "seed": 3}))
    assert runs.read_config(tmp_path) == {"task": "toy", "seed": 3}
    assert [p.name for p in tmp_path.iterdir()] == [runs.CONFIG]  # no temporary left
    (tmp_path / runs.CONFIG).write_text('{"task": ')
    with pytest.raises(runs.RunError, match=r"config\.json is not valid JSON"):
        runs.read_config(tmp_path)
    (tmp_path / runs.CONFIG).write_text("[1, 2]")
    with pytest.raises(runs.RunError, match="expected a JSON object, got list"):
        runs.read_config(tmp_path)


def test_latest_step_reads_step_folders_and_skips_a_save_cut_short(tmp_path):
    assert runs.latest_step(tmp_path) is None
    for name in ("100", "20", "300.orbax-checkpoint-tmp-17", "notes"):
        (tmp_path / runs.CHECKPOINTS / name).mkdir(parents=True)
    assert runs.latest_step(tmp_path) == 100


def test_restore_params_names_what_is_wrong_with_a_run(tmp_path):
    runs.write_config(tmp_path, json.dumps({"task": "toy"}))
    with pytest.raises(runs.RunError, match="'toy' is not a pipeline stage"):
        runs.restore_params(tmp_path)
    with pytest.raises(runs.RunError, match="a run of task 'toy', expected 'grouping'"):
        runs.restore_params(tmp_path, task="grouping")
    runs.write_config(tmp_path, json.dumps({"task": "grouping", "grouping": {
        "name": "PG-1-128", "heatmap_size": 64}}))
    with pytest.raises(runs.RunError, match=r"has no 'grouping\.grid_size' \(a run from an "
                                            r"hmapjax before the key\)"):
        runs.restore_params(tmp_path)


def test_pool_spec_of_a_run_and_of_a_run_from_before_the_key():
    assert hypotheses.PoolSpec.of_run({}) == hypotheses.PoolSpec(10.0, 60, 0.1)
    spec = hypotheses.PoolSpec(6.0, 30, 0.2)
    assert hypotheses.PoolSpec.of_run({"pool": spec.as_dict()}) == spec
    assert be.BackendConfig().pool == hypotheses.PoolSpec()
    assert be.BackendConfig(radius=6.0, n_per_channel=30, threshold=0.2).pool == spec


def test_the_back_end_draws_the_pool_the_corrnets_were_trained_on():
    spec = hypotheses.PoolSpec(6.0, 30, 0.1)
    # no config given: the runs' pool
    cfg = _pool_config(None, {"runs/a/corrnet": spec, "runs/a/corrnet_nocc": spec})
    assert (cfg.radius, cfg.n_per_channel, cfg.threshold) == (6.0, 30, 0.1)
    assert _pool_config(None, {}) == be.BackendConfig()
    # a config that agrees is kept as given
    mine = be.BackendConfig(radius=6.0, n_per_channel=30, pg_unsnapped="mask")
    assert _pool_config(mine, {"runs/a/corrnet": spec}) is mine
    # a config that draws another pool is refused, naming the run and both pools
    with pytest.raises(ValueError, match=r"runs/a/corrnet: a CorrNet trained on pools of "
                                         r"R = 6 px, N_ch = 30, threshold 0\.1 .* draws "
                                         r"R = 10 px, N_ch = 60"):
        _pool_config(be.BackendConfig(), {"runs/a/corrnet": spec})
    # runs that disagree cannot share one pool
    with pytest.raises(ValueError, match="trained on different hypothesis pools"):
        _pool_config(None, {"a": spec, "b": hypotheses.PoolSpec()})


def test_a_corrnet_run_from_before_the_pool_key_still_resumes():
    """train.config.config_diff (the resume check) reads a saved config without
    corrnet.pool as the pool such runs trained on; another pool is a difference."""
    import ml_collections

    from hmapjax.train.config import config_diff

    current = ml_collections.ConfigDict({"corrnet": {"model": "small",
                                                     "pool": hypotheses.PoolSpec().as_dict()}})
    assert config_diff({"corrnet.model": "small"}, current) == []
    current.corrnet.pool.n_per_channel = 30
    assert config_diff({"corrnet.model": "small"}, current) == [
        "corrnet.pool.n_per_channel: 60 -> 30"]
