"""The `hmapjax` command and the geometry benchmark that `make demo` runs."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from hmapjax import bop, cli, geometry

ROOT = Path(__file__).resolve().parents[1]


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "hmapjax.cli", "--help"], capture_output=True,
                         text=True, check=True).stdout
    assert "check-bop" in out and "info" in out


def _tiny_dataset(root: Path):
    box = trimesh.creation.box((100.0, 80.0, 60.0))
    bop.write_models(root / "models", [bop.Model.from_mesh(1, box.vertices, box.faces)])
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    images = {0: bop.SceneImage(0, K, 1.0, [bop.GTInstance(1, np.eye(3), np.array([0, 0, 800.0]))])}
    bop.write_scene(bop.scene_path(root, "test", 1), images)


def test_check_bop_summarises_a_dataset(tmp_path, capsys):
    """The summary, then every file hmapjax would miss (this folder has no images, masks or
    scene_gt_info.json), then the count; rc 1 (tests/test_faults.py: rc 0 when clean)."""
    _tiny_dataset(tmp_path)
    assert cli.main(["check-bop", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "1 models" in out and "split test: 1 scenes, 1 images" in out and "{1: 1}" in out
    scene = tmp_path / "test" / "000001"
    assert f"{scene / 'scene_gt_info.json'}: file not found" in out
    assert f"{scene / 'mask_visib'}: folder not found" in out
    assert f"{scene / 'rgb' / '000000.{png,jpg}'}: file not found" in out
    assert out.splitlines()[-1].startswith("3 problems in 3 files")


def test_check_bop_reports_the_bad_file(tmp_path, capsys):
    _tiny_dataset(tmp_path)
    gt = tmp_path / "test" / "000001" / "scene_gt.json"
    gt.write_text(json.dumps({"0": [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "obj_id": 1}]}))
    assert cli.main(["check-bop", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert f"{gt}: image '0', entry 0: missing key 'cam_t_m2c'" in out


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_dlt

    yield bench_dlt
    sys.path.remove(str(ROOT / "benchmarks"))


@pytest.mark.slow  # ~50 s: a benchmark run (make bench runs the full one)
def test_benchmark_runs_and_prints_goals(bench, capsys):
    bench.main(["--batch", "16", "--points-per-corner", "8", "--rounds", "1"])
    out = capsys.readouterr().out
    assert "OpenCV EPnP loop" in out and "Goals:" in out
    # On 16 poses the accuracy goal must hold whatever the timing does.
    steps = geometry.pnp.REFINE_STEPS
    assert f"[PASS] solve_pnp (refine {steps}) corner error" in out, out
