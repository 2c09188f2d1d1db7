"""The prepared accelerator script (benchmarks/device/run.sh) runs every part at toy sizes
on this CPU, so it is known to work before an accelerator is ever lent."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PARTS = ("env", "stage1", "backend", "sweep", "train")


@pytest.mark.slow  # ~2.5 min: every part of the device script at toy sizes
def test_device_script_cpu_smoke(tmp_path):
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # the script's own
    env["PYTHON"] = sys.executable
    t0 = time.perf_counter()
    proc = subprocess.run([str(REPO / "benchmarks/device/run.sh"), "--cpu-smoke", str(out)],
                          env=env, capture_output=True, text=True, timeout=600)
    took = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = (out / "summary.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in summary] == list(PARTS), summary
    assert not any("FAILED" in line or "skipped" in line for line in summary), summary
    files = sorted(p.name for p in out.iterdir())
    assert len(files) <= 8, files  # what the device tool brings back
    rec = {p: json.loads((out / f"{i + 1:02d}_{p}.json").read_text())
           for i, p in enumerate(PARTS)}
    assert all(r["done"] and r["smoke"] and r["device"].startswith("cpu") for r in rec.values())
    peak = rec["env"]["peak_flops"]
    assert peak["bf16"] > 0 and peak["fp32_default"] > 0
    rows = rec["stage1"]["throughput"]
    assert {(r["dtype"], r["batch"]) for r in rows} == {
        (d, b) for d in ("float32", "bfloat16") for b in (8,)}
    assert all(r["loss_finite"] and r["train_patches_s"] > 0 and
               0 < r["fwd_frac_peak"] for r in rows)
    assert rec["stage1"]["window_ms_float32"] > 0
    b = rec["backend"]
    assert b["batched_ms_per_window"] > 0 and b["loop_ms_per_window"] > 0
    assert b["vmapped_vs_loop"] == pytest.approx(
        b["loop_ms_per_window"] / b["batched_ms_per_window"], rel=1e-6)
    assert rec["sweep"]["sweeps"]["small"]["rel_diff"] < 1e-2  # the same training both ways
    tr = rec["train"]
    curve = tr["curve"]
    assert curve[0]["step"] == 0 and curve[-1]["step"] == tr["training"]["steps"] > 0
    assert all(0 <= c["val/max_pnp_proj2d_5px"] <= 1 for c in curve)
    print(f"device smoke: {took:.0f} s")
