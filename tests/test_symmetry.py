"""Symmetric objects: the symmetry transforms, the canonical pose (geometry/symmetry.py),
the targets made from it (data.crops.corner_targets) and the symmetric 2-D metric."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from hmapjax import metrics
from hmapjax.data.crops import corner_targets, target_symmetries
from hmapjax.geometry.symmetry import (
    CONTINUOUS_STEPS,
    canonical_pose,
    ray_rotation,
    symmetry_transforms,
    window_rotation,
)
from hmapjax.synth.objects import procedural_models

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]], np.float32)
MODELS = procedural_models(["can", "eggbox", "ape"])
APE, CAN, EGGBOX = (MODELS[i] for i in sorted(MODELS))


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix().astype(np.float32)
    t = np.stack([rng.uniform(-150, 150, n), rng.uniform(-120, 120, n),
                  rng.uniform(700, 1100, n)], -1).astype(np.float32)
    return R, t


def test_transforms_map_the_models_onto_themselves():
    assert CAN.symmetric and EGGBOX.symmetric and not APE.symmetric
    R, t = APE.symmetry_transforms()
    np.testing.assert_array_equal(R, np.eye(3)[None])
    np.testing.assert_array_equal(t, np.zeros((1, 3)))
    R, t = EGGBOX.symmetry_transforms()
    assert R.shape == (2, 3, 3)
    np.testing.assert_allclose(R[1], np.diag([-1.0, -1.0, 1.0]))
    v = EGGBOX.vertices.astype(np.float64)
    d, _ = cKDTree(v).query(v @ R[1].T + t[1])
    assert d.max() < 1e-3  # the eggbox's vertex set is its own image (mm)
    R, t = CAN.symmetry_transforms()
    assert R.shape == (CONTINUOUS_STEPS, 3, 3)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # about z: a rotation by 2 pi k / 360 (hand-checked closed form)
    a = 2 * np.pi * 90 / CONTINUOUS_STEPS
    np.testing.assert_allclose(R[90], [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0],
                                       [0, 0, 1]], atol=1e-12)
    # the can's surface maps onto itself (to its tessellation: edges of ~5 mm)
    v = CAN.vertices.astype(np.float64)
    for k in (37, 90, 211):
        d, _ = cKDTree(v).query(v @ R[k].T + t[k])
        assert np.median(d) < 2.5
    # a continuous axis through an offset, times a discrete one: BOP's products
    R2, t2 = symmetry_transforms(np.diag([-1.0, -1.0, 1.0, 1.0])[None],
                                 [{"axis": np.array([0.0, 0, 1]), "offset": np.array([5.0, 0, 0])}],
                                 steps=4)
    assert R2.shape == (8, 3, 3)
    p = np.array([5.0, 0.0, 3.0])  # on the axis: fixed by every continuous rotation
    np.testing.assert_allclose(R2[:4] @ p + t2[:4], np.tile(p, (4, 1)), atol=1e-12)


def test_ray_rotation_and_window_rotation():
    t = jnp.array([[120.0, -80.0, 900.0], [0.0, 0.0, 800.0]])
    Rr = np.asarray(ray_rotation(t))
    np.testing.assert_allclose(Rr[0] @ [0, 0, 1], np.asarray(t[0]) / np.linalg.norm(t[0]),
                               atol=1e-6)
    np.testing.assert_allclose(Rr[1], np.eye(3), atol=1e-7)
    np.testing.assert_allclose(Rr @ np.swapaxes(Rr, 1, 2), np.tile(np.eye(3), (2, 1, 1)),
                               atol=1e-6)
    # an image rotated by phi about the window centre: the window sees Rz(phi) R
    phi = 0.3
    A = jnp.array([[2 * np.cos(phi), -2 * np.sin(phi), 10.0],
                   [2 * np.sin(phi), 2 * np.cos(phi), -4.0], [0, 0, 1]])
    W = np.asarray(window_rotation(jnp.eye(3), t[1], A))
    np.testing.assert_allclose(W, Rotation.from_rotvec([0, 0, phi]).as_matrix(), atol=1e-6)


@pytest.mark.parametrize("name", ["eggbox", "can"])
def test_canonical_pose_is_a_function_of_the_appearance(name):
    """Every symmetric equivalent of a pose has one canonical pose, hence one set of corner
    targets; the canonical pose is an equivalent (same appearance); the canonical rotation
    as the window sees it is the equivalent closest to the identity."""
    model = MODELS[{"eggbox": 8, "can": 6}[name]]
    sR, st = target_symmetries(model)
    R, t = _poses(64)
    Rc, tc, k = canonical_pose(jnp.asarray(R), jnp.asarray(t), sR, st)
    corners = jnp.asarray(model.corners, jnp.float32)
    uv = corner_targets(corners, jnp.asarray(R), jnp.asarray(t), jnp.asarray(K), sym=(sR, st))
    for j in (1, len(sR) // 3, len(sR) - 1):  # poses that look the same
        Rj = R @ np.asarray(sR[j])
        tj = np.einsum("nij,j->ni", R, np.asarray(st[j])) + t
        Rcj, tcj, _ = canonical_pose(jnp.asarray(Rj), jnp.asarray(tj), sR, st)
        np.testing.assert_allclose(Rcj, Rc, atol=2e-5)
        np.testing.assert_allclose(tcj, tc, atol=1e-3)
        uvj = corner_targets(corners, jnp.asarray(Rj), jnp.asarray(tj), jnp.asarray(K),
                             sym=(sR, st))
        np.testing.assert_allclose(uvj, uv, atol=2e-3)
    # it is an equivalent: the model's points land where the GT's do (ADI ~ 0)
    # (all vertices: a subsample is not its own image; the can's is, to its tessellation)
    pts = jnp.asarray(model.vertices, jnp.float32)
    adi = metrics.adi(Rc[:16], tc[:16], jnp.asarray(R[:16]), jnp.asarray(t[:16]), pts)
    assert float(jnp.max(adi)) < (1e-2 if name == "eggbox" else 2.0)
    # the closest to the identity in the window: no equivalent has a larger trace
    W = np.asarray(window_rotation(jnp.asarray(R), jnp.asarray(t)))
    traces = np.einsum("nij,mji->nm", W, np.asarray(sR))
    np.testing.assert_allclose(traces.max(1), np.trace(np.asarray(window_rotation(
        Rc, tc)), axis1=1, axis2=2), atol=1e-4)
    if name == "can":  # the continuous case's closed form: Rz(theta*) maximises the trace
        theta = np.arctan2(W[:, 0, 1] - W[:, 1, 0], W[:, 0, 0] + W[:, 1, 1])
        got = np.arctan2(np.asarray(sR)[np.asarray(k), 1, 0], np.asarray(sR)[np.asarray(k), 0, 0])
        diff = np.angle(np.exp(1j * (got - theta)))
        assert np.abs(diff).max() <= np.pi / CONTINUOUS_STEPS + 1e-5


def test_asymmetric_targets_are_the_raw_projection():
    assert target_symmetries(APE) is None
    sym = tuple(jnp.asarray(a, jnp.float32) for a in APE.symmetry_transforms())
    R, t = _poses(8, seed=3)
    Rc, tc, k = canonical_pose(jnp.asarray(R), jnp.asarray(t), *sym)
    np.testing.assert_array_equal(Rc, R)
    np.testing.assert_array_equal(tc, t)
    assert target_symmetries(EGGBOX, canonical=False) is None


def test_eggbox_hand_checked():
    """Seen straight on (t on the optical axis), the upright eggbox turned by 180 degrees
    about its axis is canonicalised back to the identity's labels."""
    sR, st = target_symmetries(EGGBOX)
    t = jnp.array([0.0, 0.0, 900.0])
    Rz180 = jnp.diag(jnp.array([-1.0, -1.0, 1.0]))
    Rc, tc, k = canonical_pose(Rz180, t, sR, st)
    np.testing.assert_allclose(Rc, np.eye(3), atol=1e-7)
    assert int(k) == 1
    Rc, _, k = canonical_pose(jnp.eye(3), t, sR, st)
    assert int(k) == 0
    # a window rolled by 180 degrees shows the turned eggbox upright: the raw pose stays
    A = jnp.diag(jnp.array([-1.0, -1.0, 1.0])).at[:2, 2].set(127.0)
    Rc, _, k = canonical_pose(Rz180, t, sR, st, A)
    assert int(k) == 0


def test_proj2d_sym_scores_an_equivalent_pose_as_the_gt():
    sR, st = target_symmetries(EGGBOX)
    R, t = _poses(16, seed=5)
    pts = jnp.asarray(EGGBOX.vertices[::5], jnp.float32)
    Rj = jnp.asarray(R @ np.asarray(sR[1]))
    Kb = jnp.broadcast_to(jnp.asarray(K), (16, 3, 3))
    raw = metrics.proj2d(Rj, jnp.asarray(t), jnp.asarray(R), jnp.asarray(t), pts, Kb)
    sym = metrics.proj2d_sym(Rj, jnp.asarray(t), jnp.asarray(R), jnp.asarray(t), pts, Kb,
                             sR, st)
    assert float(raw.min()) > 10.0  # the flipped eggbox is far off point by point
    np.testing.assert_allclose(sym, 0.0, atol=1e-2)
    # an off pose: the min over the equivalents, checked against a loop over them
    R_off = jnp.asarray(Rotation.from_rotvec([0.02, -0.01, 0.03]).as_matrix(), jnp.float32) @ Rj
    got = metrics.proj2d_sym(R_off, jnp.asarray(t) + 3.0, jnp.asarray(R), jnp.asarray(t), pts,
                             Kb, sR, st)
    want = np.min([np.asarray(metrics.proj2d(R_off, jnp.asarray(t) + 3.0,
                                             jnp.asarray(R) @ sR[j],
                                             jnp.asarray(t) + jnp.asarray(R) @ st[j], pts, Kb))
                   for j in range(len(sR))], axis=0)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert jax.numpy.all(got < raw + 1e-3)
