"""The model zoo: trained runs shipped in the repository's zoo/ as parameters only.

    zoo/<name>/manifest.json            what made the run (command, commit, data preset and
                                        seed, training time and hardware per stage), its
                                        validation numbers, the `verify` windows' numbers,
                                        and the sha256 of every file
    zoo/<name>/models_info.json         its objects' boxes, diameters, symmetries
    zoo/<name>/stage1/obj_XXXXXX/       config.json + params.npz (runs.export_params)
    zoo/<name>/grouping/, corrnet/obj_XXXXXX/, corrnet_nocc/obj_XXXXXX/, detector/

A zoo run is a run folder like any other (`hmapjax eval --run zoo/<name>`, Estimator.from_run):
runs.restore_params checks each file it reads against the manifest. `hmapjax zoo list`
prints the runs; `hmapjax zoo verify` checks every hash and re-scores the manifest's verify
windows (a small synthetic split regenerated from its preset and seed) against the
numbers the export measured.
"""

from __future__ import annotations

import json
import tempfile
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from hmapjax import runs
from hmapjax.pipeline.estimator import MODELS_INFO

FORMAT = "hmapjax-zoo"
VERSION = 1
ROOT = Path(__file__).resolve().parents[2] / "zoo"
"""The repository's zoo/ (next to src/)."""
VERIFY_TOL_PX = 0.5
"""verify: how far a re-scored window's 2-D projection error (px) or median peak error may
lie from the manifest's (the export's own machine reproduces them to ~1e-4 px; other CPUs
round float32 differently, and the PnP solvers amplify that on the worst windows)."""
VERIFY_REL = 0.02
"""... or this fraction of the manifest's value, whichever is larger (a 300 px failure
moving by 2 px is the same failure)."""


class ZooError(ValueError):
    """A zoo run is damaged or does not reproduce its manifest (the message says which file
    or number)."""


def files_of(run_dir: Path) -> list[Path]:
    """Every file of the run but its manifest, sorted."""
    run_dir = Path(run_dir)
    return sorted(p for p in run_dir.rglob("*") if p.is_file() and p != run_dir / runs.MANIFEST)


def export_stages(src, dest, extra=None, log=print, models_info=None,
                  relative_to=None) -> dict:
    """Every stage run of the run folder `src` (runs.find_stages) as parameters only
    (runs.export_params, float16) at the same relative path under `dest` (replaced).
    extra(rel, workdir) -> dict: more of each stage's manifest entry. models_info: a
    models_info.json to ship beside them (Estimator.from_run reads it, so the run needs
    no dataset on disk); relative_to: a folder whose prefix is cut from the configs' paths
    (the exporting machine's). -> {rel: entry}."""
    import shutil

    src, dest = Path(src), Path(dest)
    found = runs.find_stages(src)
    stages = [*found["stage1"].values(), *found["stage1_search"].values(),
              *([found["grouping"]] if "grouping" in found else []),
              *found.get("corrnet", []), *found.get("corrnet_nocc", []),
              *([found["detector"]] if "detector" in found else []),
              *([found["refiner"]] if "refiner" in found else [])]
    if dest.exists():
        shutil.rmtree(dest)
    out = {}
    for wd in stages:
        rel = wd.relative_to(src).as_posix()
        out[rel] = _export_stage(wd, dest, rel, extra, log, relative_to)
    if models_info is not None:
        shutil.copy(models_info, dest / MODELS_INFO)
    return out


def _export_stage(wd, dest, rel: str, extra, log, relative_to) -> dict:
    """One stage's workdir wd as parameters only at dest/rel -> its manifest entry."""
    info = runs.export_params(wd, dest / rel)
    cfg = runs.read_config(wd)
    if relative_to is not None:
        text = (dest / rel / runs.CONFIG).read_text()
        runs.write_text(dest / rel / runs.CONFIG,
                        text.replace(str(Path(relative_to).resolve()) + "/", ""))
    log(f"  {rel}: step {info['step']}, {info['n_params']:,} parameters, "
        f"{info['bytes'] / 1e6:.2f} MB")
    return {**info, "task": cfg["task"], "steps": cfg["steps"],
            "last_eval": runs.last_eval(wd), **(extra(rel, wd) if extra else {})}


def add_stage(run_dir, wd, rel: str, extra=None, log=print, relative_to=None,
              info: dict | None = None) -> Path:
    """Export one more stage (workdir wd) into the zoo run run_dir at rel (replacing one
    there), add its manifest entry and `info`'s keys, and rewrite the manifest's hashes.
    The other stages and the verify numbers (oracle windows: stages 1-3 only) stay as
    they were."""
    import shutil

    run_dir = Path(run_dir)
    m = read_manifest(run_dir)
    bad = check_hashes(run_dir)
    if bad:
        raise ZooError(f"{run_dir}: not as its manifest says, nothing added: {bad[:3]}")
    if (run_dir / rel).exists():
        shutil.rmtree(run_dir / rel)
    m["stages"][rel] = _export_stage(Path(wd), run_dir, rel, extra, log, relative_to)
    m.update(info or {})
    for key in ("format", "version", "files"):
        m.pop(key)
    return write_manifest(run_dir, m)


def finish(dest, info: dict, verify_spec: dict, verify_data=None) -> Path:
    """Re-score verify_spec's windows with the exported run in dest (the numbers `verify`
    will compare against) and write its manifest (info must hold 'stages')."""
    data = verify_dataset(verify_spec["dataset"], verify_data)
    numbers = verify_numbers(rescore(dest, data, verify_spec))
    return write_manifest(dest, {**info, "verify": {**verify_spec, "numbers": numbers}})


def write_manifest(run_dir, info: dict) -> Path:
    """run_dir/manifest.json: `info` with the format, and the sha256 of every file."""
    run_dir = Path(run_dir)
    files = {p.relative_to(run_dir).as_posix(): runs.sha256(p) for p in files_of(run_dir)}
    m = {"format": FORMAT, "version": VERSION, **info, "files": files}
    runs.write_text(run_dir / runs.MANIFEST, json.dumps(m, indent=1, sort_keys=True) + "\n")
    return run_dir / runs.MANIFEST


def read_manifest(run_dir) -> dict:
    path = Path(run_dir) / runs.MANIFEST
    if not path.is_file():
        raise ZooError(f"{path}: no manifest (not a zoo run)")
    try:
        m = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ZooError(f"{path} is not valid JSON ({e})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise ZooError(f"{path}: not an {FORMAT} manifest")
    if m.get("version") != VERSION:
        raise ZooError(f"{path}: version {m.get('version')}, this code reads {VERSION}")
    for key in ("files", "verify", "stages"):
        if key not in m:
            raise ZooError(f"{path}: the manifest lacks {key!r}")
    return m


def list_runs(root=ROOT) -> list[dict]:
    """One row per zoo run under root: name, objects, stages, size (bytes), commit,
    training time (s), the validation numbers' summary."""
    rows = []
    for path in sorted(Path(root).glob(f"*/{runs.MANIFEST}")):
        m = read_manifest(path.parent)
        size = sum(p.stat().st_size for p in files_of(path.parent))
        rows.append({"name": path.parent.name, "path": str(path.parent),
                     "objects": m.get("objects", []), "stages": len(m["stages"]),
                     "bytes": size, "commit": m.get("commit", "?"),
                     "train_s": sum(s.get("train_s") or 0.0 for s in m["stages"].values()),
                     "hardware": m.get("hardware", "?"), "val": m.get("val", {})})
    return rows


def check_hashes(run_dir) -> list[str]:
    """Every listed file against its sha256 -> the problems ([] when all match): damaged,
    missing, and files present but not listed."""
    run_dir = Path(run_dir)
    m = read_manifest(run_dir)
    problems = []
    for rel, want in sorted(m["files"].items()):
        path = run_dir / rel
        if not path.is_file():
            problems.append(f"{path}: missing (listed in the manifest)")
        elif runs.sha256(path) != want:
            problems.append(f"{path}: damaged (its sha256 differs from the manifest's)")
    listed = set(m["files"])
    for p in files_of(run_dir):
        if p.relative_to(run_dir).as_posix() not in listed:
            problems.append(f"{p}: not listed in the manifest")
    return problems


BIG = 1e6
"""verify's stand-in for a NaN or infinite error (px)."""


def _finite(x):
    return np.minimum(np.nan_to_num(np.asarray(x, np.float64), nan=BIG, posinf=BIG), BIG)


def verify_numbers(ev) -> dict:
    """The numbers verify compares, of an evaluation (harness.evaluate): per object the
    median peak error (px) of the windows whose heatmaps it kept, and per method every
    window's 2-D projection error (px)."""
    from hmapjax.pipeline.evaluate import peak_errors

    out = {}
    for obj_id, r in ev.objects.items():
        hm = r.heatmaps
        err = peak_errors(hm, SimpleNamespace(uv=r.uv_gt[: len(hm)]), hm.shape[1])
        out[str(obj_id)] = {  # NaN and inf (nothing found, no pose) as BIG: comparable
            "windows": [list(map(int, i)) for i in r.ids],
            "peak_err_px": float(_finite(np.nanmedian(err) if np.isfinite(err).any()
                                         else np.nan)),
            "proj2d_px": {m: [round(float(x), 4) for x in _finite(p["proj2d_px"])]
                          for m, p in r.poses.items()}}
    return out


def verify_dataset(spec: dict, where=None) -> Path:
    """The verify windows' dataset: spec's synthetic preset and seed, made in `where` (a
    temporary folder when None). A folder that already holds that dataset (its synth
    manifest says the same preset and seed, every split written) is used as it is, not
    written to."""
    from hmapjax.synth import scenes
    from hmapjax.synth.presets import with_frames

    out = Path(where) if where is not None else Path(tempfile.mkdtemp(prefix="zoo-verify-"))
    preset = with_frames(spec["preset"], **spec.get("frames", {}))
    want = scenes.manifest_of(preset, int(spec["seed"]))
    try:
        made = json.loads((out / scenes.MANIFEST).read_text())
    except (OSError, ValueError):
        made = None
    if made == want and (out / "test_targets_bop19.json").is_file():
        return out
    return scenes.synthesize(out, preset, seed=int(spec["seed"]), progress=False)


def _close(got: float, want: float) -> bool:
    return abs(got - want) <= max(VERIFY_TOL_PX, VERIFY_REL * abs(want))


def compare(got: dict, want: dict, where: str) -> list[str]:
    """The verify numbers `got` against the manifest's `want` -> the differences."""
    problems = [f"{where}: object {o} was re-scored but is not in the manifest"
                for o in got if o not in want]
    for obj, w in want.items():
        g = got.get(obj)
        if g is None:
            problems.append(f"{where}: object {obj} was not re-scored")
            continue
        if g["windows"] != w["windows"]:
            problems.append(f"{where}: object {obj}'s verify windows differ from the "
                            f"manifest's (the dataset was not regenerated alike)")
            continue
        if not _close(g["peak_err_px"], w["peak_err_px"]):
            problems.append(f"{where}: object {obj} median peak error {g['peak_err_px']:.3f} "
                            f"px, the manifest says {w['peak_err_px']:.3f}")
        for m, errs in w["proj2d_px"].items():
            if len(g["proj2d_px"].get(m, [])) != len(errs):
                problems.append(f"{where}: object {obj}, {m}: {len(g['proj2d_px'].get(m, []))}"
                                f" windows re-scored, the manifest has {len(errs)}")
                continue
            for i, (a, b) in enumerate(zip(g["proj2d_px"][m], errs, strict=True)):
                if not _close(a, b):
                    problems.append(f"{where}: object {obj}, {m}, window {i}: 2-D error "
                                    f"{a:.3f} px, the manifest says {b:.3f}")
    return problems


def rescore(run_dir, data_dir, spec: dict):
    """harness.evaluate of the run on spec's windows (split, methods, max_windows)."""
    from hmapjax.pipeline import harness

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*have no stage-1 model")
        return harness.evaluate(run_dir, data_dir, spec["split"], methods=spec["methods"],
                                max_windows=int(spec["max_windows"]), progress=False,
                                timings=False)


def verify(run_dir, data_dir=None) -> list[str]:
    """Check every hash, then re-score the manifest's verify windows -> the problems ([]:
    the run is intact and reproduces its manifest). data_dir: where the verify dataset is
    (made there when absent)."""
    run_dir = Path(run_dir)
    problems = check_hashes(run_dir)
    if problems:
        return problems
    spec = read_manifest(run_dir)["verify"]
    data = verify_dataset(spec["dataset"], data_dir)
    got = verify_numbers(rescore(run_dir, data, spec))
    return compare(got, spec["numbers"], str(run_dir))
