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
