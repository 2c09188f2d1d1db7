"""`hmapjax eval`'s inputs: a run folder whose names contradict its configs, and window
limits that select nothing, are refused with a message naming the folder, key or value."""

import json

import pytest

from hmapjax import cli
from hmapjax.runs import find_stages


def _workdir(path, config):
    (path / "checkpoints").mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(config))
    return path


def test_a_stage1_folder_named_for_another_object_is_refused(tmp_path):
    run = tmp_path / "run"
    ok = _workdir(run / "stage1" / "obj_000002", {"task": "heatmap", "heatmap": {"obj_id": 2}})
    assert find_stages(run)["stage1"] == {2: ok}
    bad = _workdir(run / "stage1" / "obj_000003", {"task": "heatmap", "heatmap": {"obj_id": 2}})
    with pytest.raises(ValueError, match=r"obj_000003: the folder is named for object 3 but "
                                         r"its config.json trains object 2"):
        find_stages(run)
    # a folder not named obj_XXXXXX is classified by its config alone
    bad.rename(run / "stage1" / "mine")
    (run / "stage1" / "obj_000002" / "config.json").write_text(
        json.dumps({"task": "heatmap", "heatmap": {"obj_id": 5}}))
    with pytest.raises(ValueError, match="named for object 2 but its config.json trains "
                                         "object 5"):
        find_stages(run)


def test_max_windows_below_one_is_refused_by_name(tmp_path, capsys):
    assert cli.main(["eval", "--run", str(tmp_path), "--dataset", str(tmp_path),
                     "--max-windows", "0", "--quiet"]) == 2
    assert "--max-windows) must be at least 1, got 0" in capsys.readouterr().err


def test_stage1_for_the_search_windows_is_classified_by_its_config(tmp_path):
    """heatmap.windows "search" makes a stage-1 run the object's net for the search's
    windows (stage1_search), whatever its folder; another value is refused by name."""
    run = tmp_path / "run"
    given = _workdir(run / "stage1" / "obj_000002", {"task": "heatmap", "heatmap": {"obj_id": 2}})
    wide = _workdir(run / "stage1_search" / "obj_000002",
                    {"task": "heatmap", "heatmap": {"obj_id": 2, "windows": "search"}})
    found = find_stages(run)
    assert found["stage1"] == {2: given} and found["stage1_search"] == {2: wide}
    (wide / "config.json").write_text(json.dumps(
        {"task": "heatmap", "heatmap": {"obj_id": 2, "windows": "detector"}}))
    with pytest.raises(ValueError, match=r"stage1_search/obj_000002/config.json: "
                                         r"heatmap.windows='detector' is neither"):
        find_stages(run)
