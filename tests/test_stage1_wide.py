"""experiments/stage1_wide.py's variants: which nets each continues, and the commands that
rebuild an exported variant from nothing."""

from pathlib import Path

from experiment_module import load


def _module():
    return load("stage1_wide")


def test_each_variant_continues_its_own_nets_and_its_chain_rebuilds_it():
    sw = _module()
    zoo, work = Path("/z"), Path("/w")
    assert sw.init_dir(zoo, "wide", 3, work) == Path("/z/stage1/obj_000003")
    assert sw.init_dir(zoo, "wider", 3, work) == Path("/z/stage1/obj_000003")
    assert sw.init_dir(zoo, "scale", 3, work) == Path("/w/wide-run/stage1_search/obj_000003")
    assert sw.init_dir(zoo, "scale2", 3, work) == Path("/w/scale-run/stage1_search/obj_000003")
    c = sw.COMMAND
    assert sw._train_command("wide") == f"{c} train"
    assert sw._train_command("wider") == f"{c} train --variant wider"
    # scale continues the wide nets, scale2 scale's
    assert sw._train_command("scale2") == (f"{c} train && {c} train --variant scale && "
                                           f"{c} train --variant scale2")
    # pbr and scale3 continue the zoo's stage1_search/ nets once scale2's are exported there
    assert sw.init_dir(zoo, "pbr", 3, work) == Path("/z/stage1_search/obj_000003")
    assert sw.init_dir(zoo, "scale3", 3, work) == Path("/z/stage1_search/obj_000003")
    assert sw._train_command("pbr") == (
        f"{c} train && {c} train --variant scale && {c} train --variant scale2 && "
        f"{c} export --variant scale2 && {c} train --variant pbr")
    # pbr's cut crops come from train_pbr as well as the train split; scale3's do not
    assert "--config.heatmap.cut_splits=('train', 'train_pbr')" in sw.VARIANTS["pbr"]
    assert not any("cut_splits" in o for o in sw.VARIANTS["scale3"])
    assert [o for o in sw.VARIANTS["pbr"] if "cut_splits" not in o] == sw.VARIANTS["scale3"]
