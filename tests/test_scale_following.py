"""experiments/scale_following.py's statistic: how much a pose's depth follows the window's
scale, checked against closed forms."""

import numpy as np

from experiment_module import load


def _module():
    return load("scale_following")


def test_following_is_the_slope_of_log_depth_ratio_on_log_window_scale():
    sf = _module()
    s = np.asarray(sf.FACTORS)
    # instance i's depth ratio is c_i * s**a_i: the slope is a_i whatever the bias c_i
    a = np.array([0.0, 0.2, 0.5, 0.9, 1.0])
    c = np.array([1.0, 0.95, 1.04, 0.9, 1.1])
    ratios = c[None] * s[:, None] ** a[None]
    f = sf.following(ratios)
    assert f["n"] == 5
    np.testing.assert_allclose(f["median"], 0.5, atol=1e-12)
    assert f["lo"] <= f["median"] <= f["hi"] and f["lo"] >= 0.0 and f["hi"] <= 1.0
    # an instance without a pose at one factor (nan) is left out, not counted as 0
    ratios = np.concatenate([ratios, np.full((len(s), 1), 1.0)], axis=1)
    ratios[2, -1] = np.nan
    assert sf.following(ratios)["n"] == 5
    # a net that follows the window exactly (ratio = s) gives 1, one that reads the size 0
    np.testing.assert_allclose(sf.following(np.tile(s[:, None], (1, 3)))["median"], 1.0)
    np.testing.assert_allclose(sf.following(np.ones((len(s), 3)))["median"], 0.0)
