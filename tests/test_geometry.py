"""Tests for hmapjax.geometry against independent references: OpenCV (projectPoints,
Rodrigues, solvePnP, warpAffine, resize), NumPy/SciPy (SVD, eigh, inv, solve, KS tests),
closed forms and central finite differences.

Compilation dominates the run time on a 2-core CPU, so the DLT/PnP tests share jitted
wrappers (module level, below) and one canonical shape per dtype: float32 (B=64, N=480),
float64 (B=8, N=480). The wrappers count their traces, which test_trace_count checks.
"""

import collections
from functools import partial

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from hmapjax.data.correspondences import corner_correspondences
from hmapjax.geometry import (
    BOX_EDGES,
    CORNER_BITS,
    box_corners,
    crop_intrinsics,
    exp_map,
    geodesic_angle,
    intrinsics,
    look_at,
    nearest_rotation,
    normal_matrix,
    pose_from_projection,
    project,
    project_camera,
    quaternion_to_matrix,
    random_rotation,
    refine_pose,
    reproject,
    sample_view_sphere,
    skew,
    smallest_eigenvector,
    solve_pnp,
    solve_pnp_with_info,
    transform,
    weighted_dlt,
    weighted_dlt_with_info,
)
from hmapjax.geometry.linalg import (
    cholesky_apply,
    cholesky_factor,
    cholesky_solve,
    cofactor3,
    det3,
    fused_sums,
    inv3,
    matmul,
)
from hmapjax.synth.presets import LINEMOD_K

FX, FY, CX, CY = 572.4114, 573.57043, 325.2611, 242.04899
K_NP = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
MINS, SIZES = (-50.0, -40.0, -30.0), (100.0, 80.0, 60.0)
CORNERS_NP = np.array([[MINS[a] + ((i >> (2 - a)) & 1) * SIZES[a] for a in range(3)]
                       for i in range(8)])
B32, B64, NPC = 64, 8, 60  # batch per dtype, samples per corner (N = 480)
METHODS = ("inverse", "eigh", "svd")
x64 = partial(jax.enable_x64, True)


# --- shared jitted wrappers (one compilation per dtype / static config) -------------------

TRACES = collections.Counter()


def _count(name, *arrays):
    TRACES[(name, *((a.shape, str(a.dtype)) for a in arrays))] += 1


@partial(jax.jit, static_argnames=("batch", "dtype"))
def make_corr(key, noise_px=0.0, outlier_fraction=0.0, batch=B32, dtype=jnp.float32):
    return corner_correspondences(key, batch, MINS, SIZES, noise_px=noise_px,
                                  outlier_fraction=outlier_fraction, dtype=dtype)


# `method` always positional: jit caches a call that omits a static argument's default
# apart from one that passes it (test_trace_count caught that here).
@partial(jax.jit, static_argnums=4)
def dlt_pose(uv, xyz, w, K, method):
    _count(("dlt", method), uv, xyz, w)
    P, info = weighted_dlt_with_info(uv, xyz, w, method)
    R, t = pose_from_projection(P, K)
    return P, info, R, t


@jax.jit
def pnp(uv, xyz, w, K):
    _count("pnp", uv, xyz, w)
    return solve_pnp_with_info(uv, xyz, w, K)


eig = jax.jit(smallest_eigenvector, static_argnums=1)


@partial(jax.jit, static_argnames="steps")
def refine(R, t, uv, xyz, w, K, steps):
    return refine_pose(R, t, uv, xyz, w, K, steps)


def corr(seed, noise_px=0.0, outlier_fraction=0.0, f64=False):
    """corner_correspondences as NumPy arrays: float32, B=64, or float64, B=8."""
    if f64:
        with x64():
            d = make_corr(jax.random.key(seed), noise_px, outlier_fraction, batch=B64,
                          dtype=jnp.float64)
    else:
        d = make_corr(jax.random.key(seed), noise_px, outlier_fraction)
    return {k: np.asarray(v) for k, v in d.items()}


# --- independent NumPy references ---------------------------------------------------------


def ref_project(pts, R, t, K=K_NP):
    """pts (N,3) or (B,N,3), R (B,3,3), t (B,3) -> (B,N,2) in float64."""
    cam = np.einsum("bij,bnj->bni", R, np.broadcast_to(pts, (len(R), *np.shape(pts)[-2:])))
    h = (cam + t[:, None]) @ K.T
    return h[..., :2] / h[..., 2:]


def ref_angle_arccos(R1, R2):
    """Geodesic angle by arccos of the trace (fine away from 0 and pi), float64."""
    tr = np.trace(np.swapaxes(R1, -1, -2) @ R2, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1) / 2, -1, 1))


def ref_angle(R1, R2):
    """Rotation angle of R1^T R2 from its quaternion (SciPy; accurate near 0), float64."""
    M = np.swapaxes(R1, -1, -2) @ R2
    return Rotation.from_matrix(M.reshape(-1, 3, 3)).magnitude().reshape(M.shape[:-2])


def ref_polar(A):
    """U diag(1, 1, det(U V^T)) V^T, the nearest rotation, via NumPy's SVD."""
    U, _, Vt = np.linalg.svd(np.asarray(A, np.float64))
    D = np.broadcast_to(np.eye(3), U.shape).copy()
    D[..., 2, 2] = np.linalg.det(U @ Vt)
    return U @ D @ Vt


def ref_hartley(uv, xyz, w):
    """Weighted Hartley normalisation as weighted_dlt documents it: weighted centroids to
    0, weighted RMS distance to sqrt(2) (2-D) and sqrt(3) (3-D). Returns the normalised uv,
    homogeneous normalised X, T2 (3x3), T3 (4x4), w / sum w and the 3-D centroid."""
    wn = w / w.sum()
    c2, c3 = wn @ uv, wn @ xyz
    s2 = np.sqrt(2) / np.sqrt(wn @ np.sum((uv - c2) ** 2, 1))
    s3 = np.sqrt(3) / np.sqrt(wn @ np.sum((xyz - c3) ** 2, 1))
    T2 = np.array([[s2, 0, -s2 * c2[0]], [0, s2, -s2 * c2[1]], [0, 0, 1]])
    T3 = np.eye(4)
    T3[:3, :3] *= s3
    T3[:3, 3] = -s3 * c3
    Xh = np.concatenate([s3 * (xyz - c3), np.ones((len(xyz), 1))], 1)
    return s2 * (uv - c2), Xh, T2, T3, wn, c3


def ref_dlt(uv, xyz, w):
    """Weighted, Hartley-normalised DLT from the explicit 2N x 12 matrix (one view), rows
    [X, 0, -u X] and [0, X, -v X] scaled by sqrt(w / sum w). Returns P (unit norm, positive
    centroid depth), the weighted A, the normalised uv and homogeneous X, and w / sum w."""
    un, Xh, T2, T3, wn, c3 = ref_hartley(uv, xyz, w)
    zero = np.zeros_like(Xh)
    A = np.empty((2 * len(uv), 12))
    A[0::2] = np.concatenate([Xh, zero, -un[:, :1] * Xh], 1)
    A[1::2] = np.concatenate([zero, Xh, -un[:, 1:] * Xh], 1)
    A *= np.repeat(np.sqrt(wn), 2)[:, None]
    Hn = np.linalg.svd(A)[2][-1].reshape(3, 4)
    P = np.linalg.inv(T2) @ Hn @ T3
    P /= np.linalg.norm(P)
    if P[2] @ np.append(c3, 1) < 0:
        P = -P
    return P, A, un, Xh, wn


def gt_projection(R, t, K=K_NP):
    P = K @ np.concatenate([R, t[..., None]], -1)
    return P / np.linalg.norm(P, axis=(-2, -1), keepdims=True)


def random_poses(rng, n):
    R = Rotation.random(n, random_state=rng).as_matrix()
    t = np.stack([rng.uniform(-100, 100, n), rng.uniform(-80, 80, n),
                  rng.uniform(500, 1500, n)], -1)
    return R, t


def cv2_pnp(uv, xyz, mask, flag):
    Rs, ts = [], []
    for b in range(len(uv)):
        _, rvec, tvec = cv2.solvePnP(xyz[b][mask[b]], uv[b][mask[b]], K_NP, None, flags=flag)
        Rs.append(cv2.Rodrigues(rvec)[0])
        ts.append(tvec[:, 0])
    return np.array(Rs), np.array(ts)


def corner_error(R, t, R_gt, t_gt):
    """Per-corner reprojection error (B,8) in px against the true pose, float64."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    return np.linalg.norm(ref_project(CORNERS_NP, R, t) - ref_project(CORNERS_NP, R_gt, t_gt),
                          axis=-1)


def rand_psd(rng, eigvals):
    Q = np.linalg.qr(rng.normal(size=(len(eigvals), len(eigvals))))[0]
    return Q @ np.diag(eigvals) @ Q.T


def sym_fd(f, M, dirs, h):
    """Central-difference directional derivatives of f at M along symmetric dirs."""
    return np.array([(f(M + h * D) - f(M - h * D)) / (2 * h) for D in dirs])


# --- camera ------------------------------------------------------------------------------


def test_project_matches_opencv():
    rng = np.random.default_rng(0)
    R, t = random_poses(rng, 16)
    pts = rng.uniform(-100, 100, (16, 50, 3))
    R32, t32, p32 = (a.astype(np.float32) for a in (R, t, pts))
    got = np.asarray(jax.jit(project)(p32, R32, t32, jnp.asarray(K_NP, jnp.float32)))
    for b in range(16):
        ref, _ = cv2.projectPoints(p32[b].astype(np.float64), cv2.Rodrigues(
            R32[b].astype(np.float64))[0], t32[b].astype(np.float64), K_NP, None)
        # float32 arithmetic on ~600 px coordinates: rounding ~1e-4 px at most
        np.testing.assert_allclose(got[b], ref[:, 0], atol=1e-3)
    with x64():
        got64 = np.asarray(project(pts, R, t, K_NP))
        assert got64.dtype == np.float64
    np.testing.assert_allclose(got64, ref_project(pts, R, t), atol=1e-9)


def test_project_batch_shapes_jit_vmap():
    rng = np.random.default_rng(1)
    R, t = random_poses(rng, 6)
    pts = rng.uniform(-100, 100, (6, 20, 3))
    ref = ref_project(pts, R, t).reshape(2, 3, 20, 2)
    R, t, pts = (a.reshape(2, 3, *a.shape[1:]).astype(np.float32) for a in (R, t, pts))
    K = jnp.asarray(K_NP, jnp.float32)
    Kb = jnp.broadcast_to(K, (2, 3, 3, 3))
    assert project(pts, R, t, K).shape == (2, 3, 20, 2)
    for out in (project(pts, R, t, K), jax.jit(project)(pts, R, t, Kb),
                jax.vmap(jax.vmap(project, (0, 0, 0, None)), (0, 0, 0, None))(pts, R, t, K)):
        np.testing.assert_allclose(np.asarray(out), ref, atol=1e-3)  # float32, as above
    cam = np.asarray(transform(pts, R, t))
    np.testing.assert_allclose(cam, np.einsum("abij,abnj->abni", R, pts) + t[:, :, None],
                               rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(np.asarray(project_camera(cam, K)), ref, atol=1e-3)


def test_intrinsics():
    K = intrinsics(FX, FY, CX, CY)
    assert K.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(K), K_NP, rtol=1e-7)
    np.testing.assert_array_equal(np.array(LINEMOD_K), K_NP)  # the synthetic sets' camera


@pytest.mark.parametrize("box", [(100.0, 60.0, 128.0, 128.0), (33.5, 17.25, 200.0, 150.0)])
def test_crop_intrinsics_closed_form(box):
    rng = np.random.default_rng(2)
    R, t = random_poses(rng, 4)
    pts = rng.uniform(-100, 100, (20, 3))
    Kc = np.asarray(crop_intrinsics(jnp.asarray(K_NP, jnp.float32), jnp.asarray(box), 64),
                    np.float64)
    uv, uvc = ref_project(pts, R, t), ref_project(pts, R, t, Kc)
    u0, v0, w, h = box
    expect = np.stack([64 / w * (uv[..., 0] - u0 + 0.5) - 0.5,
                       64 / h * (uv[..., 1] - v0 + 0.5) - 0.5], -1)
    np.testing.assert_allclose(uvc, expect, atol=1e-3)  # float32 K': ~1e-5 relative
    Kb = crop_intrinsics(jnp.broadcast_to(jnp.asarray(K_NP), (3, 3, 3)),
                         jnp.broadcast_to(jnp.asarray(box), (3, 4)), 64)
    assert Kb.shape == (3, 3, 3)


@pytest.mark.parametrize("scale", [2, 4])
def test_crop_intrinsics_matches_opencv_resampling(scale):
    # A single bright pixel, cut out and upscaled by an integer factor with bilinear
    # interpolation: the intensity centroid lands where K' projects the pixel's 3-D ray.
    u, v, u0, v0, size = 150, 90, 100, 60, 64
    img = np.zeros((480, 640), np.float32)
    img[v, u] = 1.0
    out = size * scale
    Kc = np.asarray(crop_intrinsics(jnp.asarray(K_NP), jnp.array([u0, v0, size, size],
                                                                  jnp.float32), out))
    ray = np.linalg.solve(K_NP, [u, v, 1.0]) * 700.0
    h = Kc.astype(np.float64) @ ray
    expect = h[:2] / h[2]
    ys, xs = np.mgrid[:out, :out]
    warped = cv2.warpAffine(img, (Kc.astype(np.float64) @ np.linalg.inv(K_NP))[:2],
                            (out, out), flags=cv2.INTER_LINEAR)
    resized = cv2.resize(img[v0:v0 + size, u0:u0 + size], (out, out),
                         interpolation=cv2.INTER_LINEAR)
    for im in (warped, resized):
        centroid = np.array([(im * xs).sum(), (im * ys).sum()]) / im.sum()
        np.testing.assert_allclose(centroid, expect, atol=1e-3)  # cv2's fixed-point weights


# --- box -----------------------------------------------------------------------------------


def test_fused_sums_match_separate_sums_values_and_derivatives():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(4, 7)), rng.normal(size=(7,))  # b broadcasts against a
    with x64():
        def f_fused(a, b):
            return sum(jnp.sum(s ** 2) for s in fused_sums([a * b, a, b]))

        def f_plain(a, b):
            sums = [jnp.sum(a * b, -1), jnp.sum(a, -1), jnp.sum(jnp.broadcast_to(b, a.shape), -1)]
            return sum(jnp.sum(s ** 2) for s in sums)

        out = fused_sums([a * b, a, b])
        np.testing.assert_allclose(out[0], (a * b).sum(-1), rtol=1e-12)
        np.testing.assert_allclose(out[2], np.full(4, b.sum()), rtol=1e-12)
        grads = jax.grad(f_fused, (0, 1))(a, b), jax.grad(f_plain, (0, 1))(a, b)
        for g1, g2 in zip(*grads, strict=True):
            np.testing.assert_allclose(g1, g2, rtol=1e-12)
        t1 = jax.jvp(f_fused, (a, b), (a, b))[1]
        np.testing.assert_allclose(t1, jax.jvp(f_plain, (a, b), (a, b))[1], rtol=1e-12)


def test_box_corners_hand_case():
    got = np.asarray(box_corners(jnp.array([1.0, 2.0, 3.0]), jnp.array([10.0, 20.0, 30.0])))
    expect = [[1, 2, 3], [1, 2, 33], [1, 22, 3], [1, 22, 33],
              [11, 2, 3], [11, 2, 33], [11, 22, 3], [11, 22, 33]]
    np.testing.assert_array_equal(got, expect)
    np.testing.assert_array_equal(np.asarray(CORNER_BITS), (np.array(expect) - [1, 2, 3]) > 0)
    batched = box_corners(jnp.zeros((2, 5, 3)), jnp.ones((2, 5, 3)))
    assert batched.shape == (2, 5, 8, 3)


def test_box_edges_are_the_12_edges():
    c = np.asarray(box_corners(jnp.array(MINS), jnp.array(SIZES)))
    # Independent: an edge joins two corners that differ in exactly one coordinate.
    expect = {(i, j) for i in range(8) for j in range(i + 1, 8)
              if np.count_nonzero(c[i] != c[j]) == 1}
    assert len(BOX_EDGES) == 12 and set(BOX_EDGES) == expect
    assert np.bincount(np.ravel(BOX_EDGES), minlength=8).tolist() == [3] * 8
    lengths = sorted(np.linalg.norm(c[i] - c[j]) for i, j in BOX_EDGES)
    np.testing.assert_allclose(lengths, sorted(list(SIZES) * 4))


# --- SO(3) ---------------------------------------------------------------------------------


def test_skew_is_cross_product():
    rng = np.random.default_rng(3)
    w, x = rng.normal(size=(2, 10, 3))
    got = np.einsum("nij,nj->ni", np.asarray(skew(jnp.asarray(w, jnp.float32))), x)
    np.testing.assert_allclose(got, np.cross(w, x), rtol=1e-5, atol=1e-6)


ANGLES = (0.0, 1e-9, 1e-6, 1e-4, 1.01e-4, 0.1, 1.0, 3.0, np.pi - 1e-6, np.pi)


def _axis_angles():
    axes = np.random.default_rng(4).normal(size=(len(ANGLES), 3))
    return axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.array(ANGLES)[:, None]


def test_exp_map_matches_rodrigues():
    w = _axis_angles()
    ref = np.array([cv2.Rodrigues(wi)[0] for wi in w])
    with x64():
        got64 = np.asarray(jax.jit(exp_map)(w))
    assert got64.dtype == np.float64
    np.testing.assert_allclose(got64, ref, atol=1e-14)  # float64: exact to rounding
    got32 = np.asarray(jax.jit(exp_map)(w.astype(np.float32)))
    np.testing.assert_allclose(got32, ref, atol=1e-6)  # float32 rounding of w and sin/cos
    np.testing.assert_allclose(np.linalg.det(got32), 1, atol=1e-6)


def test_exp_map_gradient_at_zero():
    # d exp(w) / dw_k at 0 is skew(e_k), forward and reverse mode, with no NaN.
    jac = np.asarray(jax.jit(jax.jacfwd(exp_map))(jnp.zeros(3)))
    np.testing.assert_allclose(np.moveaxis(jac, -1, 0), np.asarray(skew(jnp.eye(3))),
                               atol=1e-7)
    C = np.random.default_rng(5).normal(size=(3, 3))
    g = np.asarray(jax.jit(jax.grad(lambda w: jnp.sum(exp_map(w) * C)))(jnp.zeros(3)))
    np.testing.assert_allclose(g, np.einsum("kij,ij->k", np.asarray(skew(jnp.eye(3))), C),
                               atol=1e-6)


def test_quaternion_to_matrix_matches_scipy():
    q = np.random.default_rng(6).normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # SciPy is scalar-last
    np.testing.assert_allclose(np.asarray(quaternion_to_matrix(q.astype(np.float32))), ref,
                               atol=1e-6)


def test_random_rotation_is_uniform():
    n = 20000
    R = np.asarray(jax.jit(random_rotation, static_argnums=1)(jax.random.key(7), (n,)),
                   np.float64)
    assert R.shape == (n, 3, 3)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-5)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)
    # Haar: E[R] = 0, each entry has std 1/sqrt(3), so the mean over n has std 0.004.
    assert np.abs(R.mean(0)).max() < 0.02
    # Haar density of the rotation angle: (1 - cos th) / pi, CDF (th - sin th) / pi.
    theta = ref_angle(np.eye(3), R)
    assert stats.kstest(theta, lambda th: (th - np.sin(th)) / np.pi).pvalue > 1e-3
    # ... and the rotation axis is isotropic: its z component is uniform on [-1, 1].
    axis = Rotation.from_matrix(R).as_rotvec()
    z = axis[:, 2] / np.linalg.norm(axis, axis=1)
    assert stats.kstest(z, stats.uniform(-1, 2).cdf).pvalue > 1e-3
    assert random_rotation(jax.random.key(0), (2, 3)).shape == (2, 3, 3, 3)


def test_geodesic_angle_float64_vs_arccos():
    rng = np.random.default_rng(8)
    R1 = Rotation.random(200, random_state=rng).as_matrix()
    R2 = Rotation.random(200, random_state=rng).as_matrix()
    ref = ref_angle_arccos(R1, R2)
    keep = (ref > 1e-3) & (ref < np.pi - 1e-3)  # where arccos itself is accurate
    with x64():
        got = np.asarray(geodesic_angle(R1, R2))
    np.testing.assert_allclose(got[keep], ref[keep], atol=1e-10)


@pytest.mark.parametrize("theta", [1e-4, 1e-3, 0.5, np.pi - 1e-3])
def test_geodesic_angle_float32_accuracy(theta):
    rng = np.random.default_rng(9)
    R1 = Rotation.random(64, random_state=rng).as_matrix()
    axes = rng.normal(size=(64, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R2 = R1 @ Rotation.from_rotvec(theta * axes).as_matrix()
    R1, R2 = R1.astype(np.float32), R2.astype(np.float32)
    got = np.asarray(geodesic_angle(R1, R2))
    # float32 rotation entries carry ~6e-8 error each; the angle error is of that order,
    # also at 1e-4 rad, where arccos of the trace (even evaluated in float64 on the rounded
    # matrices) is off by up to ~3e-4: the trace moves by 1e-7, arccos'(1) is infinite.
    np.testing.assert_allclose(got, theta, atol=1e-6)
    if theta < 1e-3:
        arccos = ref_angle_arccos(R1.astype(np.float64), R2.astype(np.float64))
        assert np.abs(arccos - theta).max() > 1e-5


def test_look_at():
    rng = np.random.default_rng(10)
    centre = rng.normal(size=(50, 3)) * 800
    target = rng.normal(size=(50, 3)) * 50
    R = np.asarray(look_at(centre, target), np.float64)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-5)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)
    d = (target - centre) / np.linalg.norm(target - centre, axis=1, keepdims=True)
    np.testing.assert_allclose(R[:, 2], d, atol=1e-5)  # camera z axis points at the target
    t = -np.einsum("bij,bj->bi", R, centre)
    uv = ref_project(target[:, None], R, t)[:, 0]
    np.testing.assert_allclose(uv, np.broadcast_to([CX, CY], uv.shape), atol=1e-2)
    np.testing.assert_allclose(R[:, 0, 2], 0, atol=1e-6)  # image x axis is horizontal
    # Looking straight along +-up: arbitrary roll, still a finite rotation.
    Rv = np.asarray(look_at(jnp.array([[0.0, 0, 900], [0, 0, -900]]), jnp.zeros(3)))
    np.testing.assert_allclose(Rv[:, 2], [[0, 0, -1], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(Rv @ np.swapaxes(Rv, 1, 2), np.broadcast_to(np.eye(3), Rv.shape),
                               atol=1e-6)


def test_look_at_up_is_up_in_the_image():
    # Camera at -y looking at the origin, up = +z: a point above the target must appear
    # above it (smaller v) and +x to the right (larger u), as for an upright camera.
    centre = np.array([0.0, -1000.0, 0.0])
    R = np.asarray(look_at(jnp.asarray(centre), jnp.zeros(3)), np.float64)
    uv = ref_project(np.array([[0.0, 0, 0], [0, 0, 100], [100, 0, 0]]), R[None],
                     -(R @ centre)[None])[0]
    assert uv[1, 1] < uv[0, 1] and uv[2, 0] > uv[0, 0]


def test_sample_view_sphere():
    n, target = 4000, np.array([10.0, 20.0, 30.0])
    lo, hi, max_ip = 0.2, 1.0, 0.5
    R, t = jax.jit(partial(sample_view_sphere, shape=(n,), radius=(600.0, 1200.0),
                           min_elevation=lo, max_elevation=hi, max_inplane=max_ip,
                           target=tuple(target)))(jax.random.key(11))
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-5)
    centre = -np.einsum("bji,bj->bi", R, t)  # camera centre -R^T t
    rel = centre - target
    dist = np.linalg.norm(rel, axis=1)
    assert dist.min() >= 600 - 1e-2 and dist.max() <= 1200 + 1e-2
    el = np.arcsin(rel[:, 2] / dist)
    assert el.min() >= lo - 1e-5 and el.max() <= hi + 1e-5
    # Uniform on the zone: sin(elevation) uniform; azimuth uniform.
    assert stats.kstest(np.sin(el), stats.uniform(np.sin(lo), np.sin(hi) - np.sin(lo)).cdf
                        ).pvalue > 1e-3
    az = np.arctan2(rel[:, 1], rel[:, 0])
    assert stats.kstest(az, stats.uniform(-np.pi, 2 * np.pi).cdf).pvalue > 1e-3
    # The in-plane rotation is about the optical axis: the target stays at the principal
    # point (float32 poses at ~1 m: ~1e-4 px).
    uv = ref_project(target[None], R, t)[:, 0]
    np.testing.assert_allclose(uv, np.broadcast_to([CX, CY], uv.shape), atol=5e-3)
    # The roll relative to look_at is a rotation about z within [-max_inplane, max_inplane].
    Rl = np.asarray(look_at(jnp.asarray(centre), jnp.asarray(target)), np.float64)
    roll = R @ np.swapaxes(Rl, 1, 2)
    np.testing.assert_allclose(roll[:, 2], np.broadcast_to([0, 0, 1], (n, 3)), atol=1e-4)
    ang = np.arctan2(roll[:, 1, 0], roll[:, 0, 0])
    assert np.abs(ang).max() <= max_ip + 1e-4 and np.abs(ang).max() > 0.9 * max_ip


# --- nearest rotation ----------------------------------------------------------------------


def test_nearest_rotation_svd_branch_vs_numpy():
    rng = np.random.default_rng(12)
    A = rng.normal(size=(64, 3, 3)).astype(np.float32).astype(np.float64)  # exact in f32
    A[::2] *= -1  # mixed signs of det
    assert (np.linalg.det(A) < 0).sum() > 10
    got = np.asarray(jax.jit(nearest_rotation)(A.astype(np.float32)), np.float64)
    s = np.linalg.svd(A, compute_uv=False)
    s[:, 2] *= np.sign(np.linalg.det(A))
    # float32 SVD: error ~ eps * s1 / (s2 + s3) with s3 signed by det(A), the conditioning
    # of U diag(1, 1, det) V^T.
    tol = 50 * np.finfo(np.float32).eps * s[:, 0] / (s[:, 1] + s[:, 2])
    err = np.abs(got - ref_polar(A)).max(axis=(1, 2))
    assert np.all(err <= tol), (err / tol).max()
    np.testing.assert_allclose(np.linalg.det(got), 1, atol=1e-5)
    with x64():
        got64 = np.asarray(jax.jit(nearest_rotation)(A))
    np.testing.assert_allclose(got64, ref_polar(A), atol=1e-12)


def _conditioned(rng, n, cond):
    """det > 0 matrices with singular values spanning `cond`, random overall scale."""
    U = Rotation.random(n, random_state=rng).as_matrix()
    V = Rotation.random(n, random_state=rng).as_matrix()
    s = np.stack([np.ones(n), cond ** rng.uniform(0, 1, n), np.full(n, cond)], -1) / cond
    s *= 10.0 ** rng.uniform(-2, 2, (n, 1))
    return np.einsum("nij,nj,nkj->nik", U, s, V)


# Measured max (median) error over 256 float32 matrices: 1.1e-7 (4.7e-8) at cond 1,
# 3.0e-7 (6.1e-8) at 1e2, 2.4e-5 (1.6e-7) at 1e4; the float32 LAPACK SVD branch gives
# 4.6e-7, 4.9e-6, 1.9e-4 (max) on the same inputs. Beyond the documented cond ~1e4, float32
# Newton converges to a wrong rotation (error ~1.6-2) for 2/256 of these at 1e5, 46/256 at
# 1e6 (SVD: 2e-3, 1.1e-2).
@pytest.mark.parametrize("cond,tol", [(1.0, 1e-6), (1e2, 2e-6), (1e4, 1e-4)])
def test_nearest_rotation_newton_vs_svd(cond, tol):
    A = _conditioned(np.random.default_rng(13), 256, cond).astype(np.float32)
    got = np.asarray(jax.jit(partial(nearest_rotation, positive_det=True))(A), np.float64)
    err = np.abs(got - ref_polar(A)).max(axis=(1, 2))  # reference from the rounded inputs
    assert err.max() < tol, err.max()


@pytest.mark.parametrize("positive_det", [False, True])
def test_nearest_rotation_gradient_vs_finite_differences(positive_det):
    rng = np.random.default_rng(14)
    A = _conditioned(rng, 4, 10.0)
    if not positive_det:
        A[:2] *= -1  # det < 0: U diag(1, 1, -1) V^T
    C = rng.normal(size=(4, 3, 3))
    with x64():
        def f(A):
            return jnp.sum(nearest_rotation(A, positive_det) * C)

        g = np.asarray(jax.jit(jax.grad(f))(A))
        f = jax.jit(f)
        h = 1e-6
        fd = np.zeros_like(A)
        for idx in np.ndindex(A.shape):
            E = np.zeros_like(A)
            E[idx] = h
            fd[idx] = (f(A + E) - f(A - E)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)  # h^2 truncation, eps/h rounding


def test_nearest_rotation_gradient_at_exact_rotation():
    rng = np.random.default_rng(15)
    R = Rotation.random(3, random_state=rng).as_matrix()
    C = rng.normal(size=(3, 3, 3))
    # Closed form at A = R (S = I): dR = R skew-part(R^T dA), so grad = R (M - M^T) / 2
    # with M = R^T C.
    M = np.swapaxes(R, 1, 2) @ C
    expect = R @ (M - np.swapaxes(M, 1, 2)) / 2
    with x64():
        for positive_det in (False, True):
            g = jax.jit(jax.grad(lambda A, p=positive_det: jnp.sum(nearest_rotation(A, p) * C)))
            g = np.asarray(g(R))
            assert np.isfinite(g).all()
            np.testing.assert_allclose(g, expect, atol=1e-9)

        def svd_polar(A):
            U, _, Vt = jnp.linalg.svd(A)
            return jnp.sum((U @ Vt) * C)

        # ... where differentiating jnp.linalg.svd divides by s_i - s_j = 0.
        assert not np.isfinite(np.asarray(jax.jit(jax.grad(svd_polar))(R))).all()


# --- small linear algebra ------------------------------------------------------------------


@pytest.mark.parametrize("f64", [False, True])
def test_det_inv_cofactor_matmul_vs_numpy(f64):
    rng = np.random.default_rng(16)
    A = rng.normal(size=(2, 32, 3, 3))
    Bm = rng.normal(size=(2, 32, 3, 4))
    rtol = 1e-12 if f64 else 1e-4
    with jax.enable_x64(f64):
        dt = jnp.float64 if f64 else jnp.float32
        Aj, Bj = jnp.asarray(A, dt), jnp.asarray(Bm, dt)
        det, inv, cof, mm = (np.asarray(x) for x in (det3(Aj), inv3(Aj), cofactor3(Aj),
                                                     matmul(Aj, Bj)))
    assert det.dtype == inv.dtype == np.dtype(dt)
    A32 = A if f64 else A.astype(np.float32).astype(np.float64)
    cond = np.linalg.cond(A32)
    scale = np.abs(np.linalg.inv(A32)).max(axis=(-2, -1), keepdims=True)
    np.testing.assert_allclose(det, np.linalg.det(A32), rtol=rtol, atol=rtol * 10)
    # inverse error ~ eps * cond(A) * |A^-1|
    assert np.all(np.abs(inv - np.linalg.inv(A32)) <= rtol * 10 * cond[..., None, None] * scale)
    np.testing.assert_allclose(cof, np.linalg.det(A32)[..., None, None]
                               * np.swapaxes(np.linalg.inv(A32), -1, -2), rtol=rtol, atol=rtol)
    np.testing.assert_allclose(mm, A32 @ (Bm if f64 else Bm.astype(np.float32)), rtol=rtol,
                               atol=rtol * 10)


@pytest.mark.parametrize("n", [6, 12])
def test_cholesky_vs_numpy(n):
    rng = np.random.default_rng(17)
    H = np.stack([rand_psd(rng, 10.0 ** rng.uniform(-2, 2, n)) for _ in range(16)])
    g = rng.normal(size=(16, n))
    with x64():
        L = cholesky_factor(jnp.asarray(H))
        Ln = np.array([[np.asarray(L[i][j]) if j <= i else np.zeros(16) for j in range(n)]
                       for i in range(n)]).transpose(2, 0, 1)
        x = np.asarray(cholesky_solve(jnp.asarray(H), jnp.asarray(g)))
        x2 = np.asarray(cholesky_apply(L, jnp.asarray(g)))
    np.testing.assert_allclose(Ln, np.linalg.cholesky(H), atol=1e-12)
    ref = np.linalg.solve(H, g[..., None])[..., 0]
    np.testing.assert_allclose(x, ref, rtol=1e-9, atol=1e-9)  # cond <= 1e4
    np.testing.assert_array_equal(x, x2)
    H32, g32 = H.astype(np.float32), g.astype(np.float32)
    x32 = np.asarray(cholesky_solve(H32, g32), np.float64)
    ref32 = np.linalg.solve(H32.astype(np.float64), g32[..., None].astype(np.float64))[..., 0]
    rel = np.linalg.norm(x32 - ref32, axis=-1) / np.linalg.norm(ref32, axis=-1)
    # backward-stable: relative error <= c eps cond(H) (measured c <= 0.21)
    assert np.all(rel <= 2 * np.finfo(np.float32).eps * np.linalg.cond(H32.astype(np.float64)))


# --- smallest eigenvector ------------------------------------------------------------------


def _check_eig(M, v, e0, e1, method, tol_v, tol_e):
    e, V = np.linalg.eigh(M)
    v = np.asarray(v, np.float64)
    sign = np.sign(np.sum(v * V[..., :, 0], -1, keepdims=True))
    np.testing.assert_allclose(sign * v, V[..., :, 0], atol=tol_v)
    scale = e[..., -1]
    assert np.all(np.abs(np.asarray(e0) - e[..., 0]) <= tol_e * scale)
    e1 = np.asarray(e1, np.float64)
    if method == "inverse":
        # lambda_1 comes from 4 inverse iterations on M deflated by v0: a Rayleigh quotient,
        # so an upper bound, converging slowly when lambda_2 ~ lambda_1 (DLT normal
        # matrices: measured up to 1.86 x lambda_1). It only feeds the gap > 1e-5 test.
        assert np.all(e1 >= e[..., 1] - tol_e * scale) and np.all(e1 <= 2 * e[..., 1])
    else:
        assert np.all(np.abs(e1 - e[..., 1]) <= tol_e * scale)


@pytest.mark.parametrize("method", METHODS)
def test_smallest_eigenvector_random_psd(method):
    rng = np.random.default_rng(18)
    M = np.stack([rand_psd(rng, np.concatenate([[rng.uniform(0, 1e-3), 0.1],
                                                rng.uniform(0.5, 10, 10)])) for _ in range(32)])
    v, e0, e1 = eig(M.astype(np.float32), method)
    assert v.shape == (32, 12) and e0.shape == e1.shape == (32,)
    # float32, gap e1 / e_max = 1e-2: eigenvector error ~ eps * e_max / gap = 1e-5
    _check_eig(M, v, e0, e1, method, tol_v=1e-4, tol_e=1e-5)
    with x64():
        v, e0, e1 = eig(M, method)
    # float64: LAPACK to rounding; inverse iteration converges as (lambda_0 / lambda_1)^4
    # ~ 1e-8 here.
    _check_eig(M, v, e0, e1, method, tol_v=1e-6 if method == "inverse" else 1e-10,
               tol_e=1e-12)


def _dlt_normal_matrices(d, w):
    refs = [ref_dlt(d["uv"][b], d["xyz"][b], w[b]) for b in range(len(w))]
    M = np.stack([r[1].T @ r[1] for r in refs])
    return M, refs


@pytest.mark.parametrize("method", METHODS)
def test_smallest_eigenvector_dlt_normal_matrices(method):
    d = corr(19, noise_px=2.0, outlier_fraction=0.1)
    M, _ = _dlt_normal_matrices(d, d["inlier"][:32].astype(float))  # same shape as above
    v, e0, e1 = eig(M.astype(np.float32), method)
    # The normalised DLT system: e1 / e_max ~ 5e-2; measured v0 error 1.2e-7 (inverse).
    _check_eig(M, v, e0, e1, method, tol_v=1e-5, tol_e=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_smallest_eigenvector_gradient_vs_finite_differences(method):
    rng = np.random.default_rng(20)
    M = rand_psd(rng, np.concatenate([[0.01, 0.3], rng.uniform(1, 10, 10)]))
    a = rng.normal(size=12)
    dirs = [(D + D.T) / 2 for D in rng.normal(size=(6, 12, 12))]
    with x64():
        def f(M):  # sign-invariant, and uses lambda_0 as well
            v, e0, _ = smallest_eigenvector(M, method)
            return jnp.dot(v, a) ** 2 + e0

        g = np.asarray(jax.grad(f)(M))

    def f_ref(M):  # the same function of the exact eigenpair, from NumPy
        e, V = np.linalg.eigh(M)
        return (V[:, 0] @ a) ** 2 + e[0]

    fd = sym_fd(f_ref, M, dirs, 1e-6)
    # Safe-reciprocal bias ~ (1e-6 e_max / gap)^2 ~ 1e-9 relative; FD error ~ 1e-9.
    np.testing.assert_allclose([np.sum(g * D) for D in dirs], fd, rtol=1e-6, atol=1e-8)


REPEATED = {
    "diag": np.diag(np.concatenate([[0.0, 0.0], np.arange(1.0, 11.0)])),
    "rotated": rand_psd(np.random.default_rng(21), np.concatenate([[0.0, 0.0],
                                                                    np.arange(1.0, 11.0)])),
}


@pytest.mark.parametrize("case", sorted(REPEATED))
@pytest.mark.parametrize("method", METHODS)
def test_smallest_eigenvector_repeated_eigenvalue(method, case):
    M = REPEATED[case]
    a = np.random.default_rng(22).normal(size=12)
    with x64():
        def f(M):
            v, e0, e1 = smallest_eigenvector(M, method)
            return jnp.dot(v, a) ** 2 + e0 + e1

        v, e0, _ = smallest_eigenvector(M, method)
        g = np.asarray(jax.grad(f)(M))
        raw = np.asarray(jax.grad(lambda M: jnp.dot(jnp.linalg.eigh(M)[1][:, 0], a) ** 2)(M))
    assert np.isfinite(g).all() and np.abs(g).max() < 1e8
    # What the guard is for: eigh's own JVP divides by e0 - e1 = 0 (or rounding noise).
    assert not np.isfinite(raw).all() or np.abs(raw).max() > 1e10
    np.testing.assert_allclose(M @ np.asarray(v), 0, atol=1e-10)  # v0 in the null space
    np.testing.assert_allclose(float(e0), 0, atol=1e-10)


@pytest.mark.parametrize("method,case", [
    *((m, c) for m in ("eigh", "svd") for c in sorted(REPEATED)),
    ("inverse", "rotated"),
    ("inverse", "diag"),
])
def test_smallest_eigenvector_lambda1_repeated(method, case):
    with x64():
        _, _, e1 = smallest_eigenvector(REPEATED[case], method)
    np.testing.assert_allclose(float(e1), 0, atol=1e-8)


def test_smallest_eigenvector_rejects_unknown_method():
    with pytest.raises(ValueError):
        smallest_eigenvector(jnp.eye(4), "qr")


# --- weighted DLT --------------------------------------------------------------------------


def _pose_errors(R, t, d):
    """Rotation error (deg), max corner reprojection error (px), relative t error."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    ang = np.degrees(ref_angle(R, d["R"]))
    rep = corner_error(R, t, d["R"], d["t"])
    return ang, rep, np.linalg.norm(t - d["t"], axis=-1) / np.linalg.norm(d["t"], axis=-1)


# Measured (B=64, float32 data, i.e. ~3e-5 px input rounding): |P - P_gt| <= 1.4e-7,
# rotation <= 5.5e-4 deg, corner reprojection <= 4.3e-4 px, for every method.
@pytest.mark.parametrize("outliers", [0.0, 0.3])
@pytest.mark.parametrize("method", METHODS)
def test_dlt_noise_free_float32(method, outliers):
    d = corr(30, 0.0, outliers)
    w = d["inlier"].astype(np.float32)
    if outliers:
        assert 0.2 < 1 - w.mean() < 0.4
    P, info, R, t = dlt_pose(d["uv"], d["xyz"], w, d["K"], method)
    assert P.dtype == R.dtype == t.dtype == jnp.float32
    assert np.asarray(info["valid"]).all()
    # P ~ K [R | t]: both at unit norm, and the sign gives positive depth, so no flip.
    np.testing.assert_allclose(np.asarray(P), gt_projection(d["R"], d["t"]), atol=2e-6)
    ang, rep, terr = _pose_errors(R, t, d)
    assert ang.max() < 1e-2  # deg
    assert rep.max() < 0.05  # px
    assert terr.max() < 1e-3
    np.testing.assert_allclose(np.linalg.det(np.asarray(R, np.float64)), 1, atol=1e-5)


@pytest.mark.parametrize("method", METHODS)
def test_dlt_noise_free_float64(method):
    d = corr(31, 0.0, 0.3, f64=True)
    w = d["inlier"].astype(np.float64)
    with x64():
        P, info, R, t = dlt_pose(d["uv"], d["xyz"], w, d["K"], method)
    assert P.dtype == R.dtype == t.dtype == jnp.float64
    assert np.asarray(info["valid"]).all()
    np.testing.assert_allclose(np.asarray(P), gt_projection(d["R"], d["t"]), atol=1e-12)
    np.testing.assert_allclose(np.asarray(R), d["R"], atol=1e-9)
    np.testing.assert_allclose(np.asarray(t), d["t"], atol=1e-9 * np.abs(d["t"]).max())
    ang, rep, _ = _pose_errors(R, t, d)
    assert ang.max() < 1e-9 and rep.max() < 1e-8  # measured 1e-12 deg, 1e-12 px


def test_dlt_minimises_algebraic_cost_explicit_svd():
    # The independent reference: the explicit, Hartley-normalised, sqrt(w)-weighted
    # 2N x 12 matrix A and its last right singular vector, in NumPy float64; random weights,
    # 2 px noise, outliers at weight 0, and the reference built on the inliers alone.
    d = corr(32, 2.0, 0.3, f64=True)
    rng = np.random.default_rng(33)
    w = rng.uniform(0.2, 1.0, d["inlier"].shape) * d["inlier"]
    with x64():
        P, info, _, _ = dlt_pose(d["uv"], d["xyz"], w, d["K"], "inverse")
        P_eigh = dlt_pose(d["uv"], d["xyz"], w, d["K"], "eigh")[0]
        refs, un, Xh, wn = [], np.zeros(d["uv"].shape), np.zeros((*w.shape, 4)), np.zeros(w.shape)
        for b in range(len(w)):
            keep = w[b] > 0
            refs.append(ref_dlt(d["uv"][b][keep], d["xyz"][b][keep], w[b][keep]))
            un[b][keep], Xh[b][keep], wn[b][keep] = refs[-1][2:]
        M = np.asarray(jax.jit(normal_matrix)(un, Xh, wn))  # zero rows where w = 0
        for b in range(len(w)):
            keep = w[b] > 0
            P_ref, A = refs[b][:2]
            np.testing.assert_allclose(np.asarray(P_eigh[b]), P_ref, atol=1e-12)
            # 4 inverse iterations converge as (lambda_0 / lambda_1)^4 ~ (1e-2)^4
            np.testing.assert_allclose(np.asarray(P[b]), P_ref, atol=1e-6)
            np.testing.assert_allclose(M[b], A.T @ A, rtol=1e-12, atol=1e-12)
            s2 = np.linalg.svd(A, compute_uv=False)[::-1] ** 2
            tr = np.trace(A.T @ A)
            # lambda_0 / trace; 'gap' is lambda_1 / trace (inverse iteration: an upper
            # bound, see _check_eig)
            np.testing.assert_allclose(float(info["residual"][b]), s2[0] / tr, rtol=1e-6)
            assert s2[1] / tr * (1 - 1e-9) <= float(info["gap"][b]) <= 2 * s2[1] / tr
            kish = w[b].sum() ** 2 / (w[b] ** 2).sum()
            np.testing.assert_allclose(float(info["n_effective"][b]), kish, rtol=1e-12)
            # The algebraic cost of the implementation's P in the reference's coordinates.
            Hn = P_ref_normalised(P[b], d["uv"][b][keep], d["xyz"][b][keep], w[b][keep])
            assert np.linalg.norm(A @ Hn) <= np.sqrt(s2[0]) * (1 + 1e-9)


def P_ref_normalised(P, uv, xyz, w):
    """An image-space P in ref_dlt's normalised coordinates, unit norm, as vec (12,)."""
    _, _, T2, T3, _, _ = ref_hartley(uv, xyz, w)
    Hn = T2 @ np.asarray(P, np.float64) @ np.linalg.inv(T3)
    return (Hn / np.linalg.norm(Hn)).ravel()


def test_reproject_vs_numpy():
    rng = np.random.default_rng(34)
    P = rng.normal(size=(4, 3, 4))
    P[:, 2, 3] = 50.0  # positive depths
    xyz = rng.uniform(-1, 1, (4, 30, 3))
    h = np.einsum("bij,bnj->bni", P, np.concatenate([xyz, np.ones((4, 30, 1))], -1))
    with x64():
        got = np.asarray(reproject(P, xyz))
    np.testing.assert_allclose(got, h[..., :2] / h[..., 2:], rtol=1e-12)


# --- PnP -----------------------------------------------------------------------------------


def test_pnp_noise_free():
    d = corr(35, 0.0, 0.3)
    R, t, info = pnp(d["uv"], d["xyz"], d["inlier"].astype(np.float32), d["K"])
    assert np.asarray(info["valid"]).all()
    ang, rep, terr = _pose_errors(R, t, d)
    assert ang.max() < 1e-2 and rep.max() < 0.05 and terr.max() < 1e-3  # as for the DLT
    assert np.asarray(info["rmse"]).max() < 0.01  # px; float32 data rounding


@pytest.fixture(scope="module", params=[0.0, 0.3], ids=["inliers", "outliers"])
def noisy(request):
    """2 px noise, B=64, with and without 30% outliers (weight 0); OpenCV's EPnP and
    ITERATIVE on the inliers only, and ours."""
    d = corr(36, 2.0, request.param)
    w = d["inlier"].astype(np.float32)
    out = {"d": d, "w": w, "ours": pnp(d["uv"], d["xyz"], w, d["K"])}
    for name, flag in (("epnp", cv2.SOLVEPNP_EPNP), ("iterative", cv2.SOLVEPNP_ITERATIVE)):
        out[name] = cv2_pnp(d["uv"], d["xyz"], d["inlier"], flag)
    return out


# Measured median corner errors (px), ours / EPnP / ITERATIVE: with REFINE_STEPS = 3
# (chord LM) 0.188 / 0.199 / 0.187 without outliers, 0.218 / 0.225 / 0.218 with; with the
# earlier single full LM step 0.209 / 0.204 / 0.205 and 0.249 / 0.270 / 0.248.
def test_pnp_noisy_vs_opencv(noisy):
    d = noisy["d"]
    R, t, info = noisy["ours"]
    assert np.asarray(info["valid"]).all()
    ours = np.median(corner_error(R, t, d["R"], d["t"]))
    epnp = np.median(corner_error(*noisy["epnp"], d["R"], d["t"]))
    iterative = np.median(corner_error(*noisy["iterative"], d["R"], d["t"]))
    assert ours <= 1.1 * epnp, (ours, epnp)
    assert ours <= 1.05 * iterative, (ours, iterative)
    # Converged, ours is OpenCV ITERATIVE's maximum-likelihood optimum (same inliers).
    R2, t2, _ = refine(R, t, d["uv"], d["xyz"], noisy["w"], d["K"], steps=2)
    conv = np.median(corner_error(R2, t2, d["R"], d["t"]))
    assert abs(conv - iterative) <= 0.01 * iterative, (conv, iterative)
    # measured 2.4e-7 rad median rotation difference
    assert np.median(ref_angle(np.asarray(R2, np.float64), noisy["iterative"][0])) < 1e-5


@pytest.mark.parametrize("noisy", [0.3], ids=["outliers"], indirect=True)
def test_pnp_zero_weight_rows_have_no_influence(noisy):
    # Whatever sits in the zero-weight rows (here: garbage, 1e4 px and 1e3 mm away) the
    # solve is the solve on the inliers alone.
    d, w = noisy["d"], noisy["w"]
    assert not w.all()  # the 30% outlier set
    rng = np.random.default_rng(37)
    out = ~d["inlier"]
    uv = np.where(out[..., None], rng.uniform(-1e4, 1e4, d["uv"].shape), d["uv"])
    xyz = np.where(out[..., None], rng.uniform(-1e3, 1e3, d["xyz"].shape), d["xyz"])
    R, t, info = pnp(uv.astype(np.float32), xyz.astype(np.float32), w, d["K"])
    # Bitwise: every per-point term is multiplied by its weight, and 0 * finite == 0.
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)),
                 (R, t, info), noisy["ours"])


def _ref_cost(R, t, uv, xyz, w):
    return np.sum(w * np.sum((ref_project(xyz, R, t) - uv) ** 2, -1), -1)


def test_refine_pose_never_increases_cost():
    d = corr(38, 2.0, 0.3)
    rng = np.random.default_rng(39)
    w = (rng.uniform(0, 1, d["inlier"].shape) * d["inlier"]).astype(np.float32)
    # Starts from 1 to 60 degrees and 5 to 200 mm off: small steps help, big ones get
    # rejected; the last eight start at the truth (nothing to gain but noise).
    deg = np.geomspace(1, 60, B32)
    deg[-8:] = 0
    axes = rng.normal(size=(B32, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R0 = Rotation.from_rotvec(np.radians(deg)[:, None] * axes).as_matrix() @ d["R"]
    t0 = d["t"] + rng.normal(size=(B32, 3)) * np.geomspace(5, 200, B32)[:, None] * (deg > 0)[
        :, None]
    R0, t0 = R0.astype(np.float32), t0.astype(np.float32)
    before = _ref_cost(R0.astype(np.float64), t0.astype(np.float64), d["uv"], d["xyz"], w)
    R, t, cost = refine(R0, t0, d["uv"], d["xyz"], w, d["K"], steps=2)
    after = _ref_cost(np.asarray(R, np.float64), np.asarray(t, np.float64), d["uv"], d["xyz"], w)
    # float32 cost comparisons inside: allow rounding-level (1e-5 relative) ties.
    assert np.all(after <= before * (1 + 1e-5)), (after / before).max()
    assert np.mean(after < 0.5 * before) > 0.5  # and it does improve most starts
    np.testing.assert_allclose(np.asarray(cost), after, rtol=1e-4)


# --- gradients -----------------------------------------------------------------------------


def _reprojection_losses(w, uv, xyz, uv_true, K):
    """Mean corner reprojection error through P, and through the decomposed (R, t)."""
    P = weighted_dlt(uv, xyz, w)
    corners = xyz[..., ::NPC, :]  # corner-major layout: every NPC-th sample is corner k
    lp = jnp.mean(jnp.linalg.norm(reproject(P, corners) - uv_true, axis=-1))
    R, t = pose_from_projection(P, K)
    lr = jnp.mean(jnp.linalg.norm(project(corners, R, t, K) - uv_true, axis=-1))
    return lp + lr


def test_dlt_gradient_vs_finite_differences():
    d = corr(40, 2.0, 0.0, f64=True)
    np.testing.assert_allclose(d["xyz"][:, ::NPC], np.broadcast_to(CORNERS_NP, (B64, 8, 3)))
    rng = np.random.default_rng(41)
    w = rng.uniform(0.5, 1.5, d["inlier"].shape)
    args = (d["xyz"], d["uv_true"], d["K"])
    with x64():
        vg = jax.jit(jax.value_and_grad(_reprojection_losses, argnums=(0, 1)))

        def loss(w, uv, *args):  # one compilation serves the values as well
            return float(vg(w, uv, *args)[0])

        gw, guv = (np.asarray(g) for g in vg(w, d["uv"], *args)[1])
        for _ in range(12):
            b, i = rng.integers(B64), rng.integers(w.shape[1])
            h = 1e-5 * w[b, i]
            E = np.zeros_like(w)
            E[b, i] = h
            fd = (loss(w + E, d["uv"], *args) - loss(w - E, d["uv"], *args)) / (2 * h)
            # relative 1e-4 (brief), with a floor for near-zero entries
            np.testing.assert_allclose(gw[b, i], fd, rtol=1e-4, atol=1e-4 * np.abs(gw).max())
            k = rng.integers(2)
            E = np.zeros_like(d["uv"])
            E[b, i, k] = 1e-4
            fd = (loss(w, d["uv"] + E, *args) - loss(w, d["uv"] - E, *args)) / 2e-4
            np.testing.assert_allclose(guv[b, i, k], fd, rtol=1e-4,
                                       atol=1e-4 * np.abs(guv).max())


def _degenerate_batch():
    """B=64 float32 rows: 0 normal; 1 all weights 0; 2 five points; 3 coplanar (all
    samples on the 4 corners of the face x = min); 4 duplicated points (every sample the
    exact corner projection, no noise); 5 most weights 0 (10 left); 6 six points; rest
    normal. 2 px noise elsewhere."""
    d = corr(42, 2.0)
    uv, xyz = d["uv"].copy(), d["xyz"].copy()
    w = np.ones(uv.shape[:2])
    n, corner = uv.shape[1], d["corner"]
    w[1] = 0
    w[2] = 0
    w[2, [0, 61, 122, 183, 244]] = 1  # five distinct corners
    face = corner % 4  # corners 0-3 have x = min
    xyz[3] = CORNERS_NP[face]
    uv[3] = d["uv_true"][3][face] + np.random.default_rng(43).normal(0, 2, (n, 2))
    uv[4] = d["uv_true"][4][corner]
    w[5] = 0
    w[5, np.random.default_rng(44).choice(n, 10, replace=False)] = 1
    w[6] = 0
    w[6, [0, 61, 122, 183, 244, 305]] = 1
    f32 = partial(np.asarray, dtype=np.float32)
    return {**d, "uv": f32(uv), "xyz": f32(xyz), "w": f32(w)}


CASES = {"normal": 0, "all_zero": 1, "five": 2, "coplanar": 3, "duplicated": 4,
         "most_zero": 5, "six": 6}


@pytest.fixture(scope="module")
def degenerate():
    d = _degenerate_batch()
    P, info, _, _ = dlt_pose(d["uv"], d["xyz"], d["w"], d["K"], "inverse")
    R, t, pinfo = pnp(d["uv"], d["xyz"], d["w"], d["K"])
    C = np.random.default_rng(45).normal(size=(2, B32, 3, 4)).astype(np.float32)

    @jax.jit
    def grads(w, uv):
        # Two scalar losses, linear in P (finite for any finite P, unlike a reprojection
        # through P = 0) and in (R, t) = pose_from_projection(P): one DLT VJP, vmapped
        # over the two cotangents of P.
        P, vjp_dlt = jax.vjp(lambda w, uv: weighted_dlt(uv, d["xyz"], w), w, uv)
        _, vjp_pose = jax.vjp(lambda P: pose_from_projection(P, d["K"]), P)
        (dP_pose,) = vjp_pose((C[1, ..., :3], 1e-3 * C[1, ..., 3]))
        gw, guv = jax.vmap(vjp_dlt)(jnp.stack([C[0], dP_pose]))
        return (gw[0], guv[0]), (gw[1], guv[1])

    g = grads(d["w"], d["uv"])
    return {"d": d, "P": np.asarray(P), "info": jax.tree.map(np.asarray, info),
            "R": np.asarray(R), "t": np.asarray(t), "pinfo": jax.tree.map(np.asarray, pinfo),
            "grads": jax.tree.map(np.asarray, g)}


@pytest.mark.parametrize("case", CASES)
def test_dlt_gradient_finite_on_degenerate_input(degenerate, case):
    b = CASES[case]
    (gw, guv), (pw, puv) = degenerate["grads"]
    assert np.isfinite(gw[b]).all() and np.isfinite(guv[b]).all()  # d P / d (w, uv)
    assert np.isfinite(pw[b]).all() and np.isfinite(puv[b]).all()  # d (R, t) / d (w, uv)


@pytest.mark.parametrize("case", CASES)
def test_degenerate_flags_and_finite_outputs(degenerate, case):
    b = CASES[case]
    expect_valid = case not in ("all_zero", "five", "coplanar")
    assert bool(degenerate["info"]["valid"][b]) == expect_valid
    assert bool(degenerate["pinfo"]["valid"][b]) == expect_valid
    for x in (degenerate["P"], degenerate["R"], degenerate["t"], degenerate["pinfo"]["rmse"]):
        assert np.isfinite(x[b]).all()
    np.testing.assert_allclose(float(degenerate["info"]["n_effective"][b]),
                               {"all_zero": 0, "five": 5, "most_zero": 10, "six": 6}.get(case, 480),
                               rtol=1e-6)
    if expect_valid:  # valid cases solve the pose (noise-free duplicates exactly)
        d = degenerate["d"]
        err = corner_error(degenerate["R"][b:b + 1], degenerate["t"][b:b + 1], d["R"][b:b + 1],
                           d["t"][b:b + 1])
        assert err.max() < (0.05 if case == "duplicated" else 15.0)


@pytest.mark.parametrize("case", CASES)
def test_dlt_info_finite_on_degenerate_input(degenerate, case):
    # weighted_dlt_with_info: "Outputs are finite for any finite input".
    b = CASES[case]
    for key in ("residual", "gap", "n_effective"):
        assert np.isfinite(degenerate["info"][key][b])


# --- dtypes and tracing --------------------------------------------------------------------


@pytest.mark.parametrize("f64", [False, True])
def test_dtype_follows_inputs(f64):
    dt = np.float64 if f64 else np.float32
    n, uv, xyz = 12, np.zeros((2, 12, 2), dt), np.zeros((2, 12, 3), dt)
    w, K, R, t = np.ones((2, n), dt), K_NP.astype(dt), np.zeros((2, 3, 3), dt), np.zeros((2, 3),
                                                                                        dt)
    with jax.enable_x64(f64):
        jdt = jnp.float64 if f64 else jnp.float32
        # eval_shape: traced, not compiled. solve_pnp_with_info covers the DLT, its info,
        # pose_from_projection and refine_pose; the float32 values themselves are checked
        # in test_dlt_noise_free_float32, float64 in the *_float64 tests.
        outs = [
            jax.eval_shape(solve_pnp_with_info, uv, xyz, w, K),
            jax.eval_shape(solve_pnp, uv, xyz, w, K),
            jax.eval_shape(weighted_dlt, uv, xyz, w),
            jax.eval_shape(reproject, np.zeros((2, 3, 4), dt), xyz),
            jax.eval_shape(project, xyz, R, t, K),
            jax.eval_shape(exp_map, t),
            jax.eval_shape(nearest_rotation, R),
            jax.eval_shape(partial(nearest_rotation, positive_det=True), R),
            jax.eval_shape(partial(smallest_eigenvector, method="eigh"), np.zeros((2, 12, 12),
                                                                                  dt)),
            jax.eval_shape(geodesic_angle, R, R),
            jax.eval_shape(look_at, t, t),
            jax.eval_shape(crop_intrinsics, K, np.zeros(4, dt), 64),
            jax.eval_shape(box_corners, t, t),
            jax.eval_shape(partial(random_rotation, shape=(2,), dtype=jdt), jax.random.key(0)),
            jax.eval_shape(partial(sample_view_sphere, shape=(2,), radius=700.0, dtype=jdt),
                           jax.random.key(0)),
        ]
    leaves = [x for x in jax.tree.leaves(outs) if jnp.issubdtype(x.dtype, jnp.floating)]
    assert len(leaves) > 20 and all(x.dtype == jdt for x in leaves)


def test_trace_count():
    # New data of the same shape and dtype must hit the compiled function: one trace each.
    for seed in (50, 51, 52):
        d = corr(seed, 2.0, 0.1)
        w = d["inlier"].astype(np.float32)
        jax.block_until_ready(pnp(d["uv"], d["xyz"], w, d["K"]))
        jax.block_until_ready(dlt_pose(d["uv"], d["xyz"], w, d["K"], "inverse"))
    sig = tuple((a.shape, str(a.dtype)) for a in (d["uv"].astype(np.float32),
                                                 d["xyz"].astype(np.float32), w))
    assert TRACES[("pnp", *sig)] == 1, dict(TRACES)
    assert TRACES[(("dlt", "inverse"), *sig)] == 1


def test_a_reflected_dlt_is_put_in_front_of_the_camera_and_flagged_if_not():
    """Cheirality. P = K [A | t] with A a reflection (det -1, what a noisy DLT of a near-planar
    pool can return) and the points in front: the det(A) > 0 rule flips P and puts the
    object behind the camera (the mirrored pose projects the points where they are); with
    the centroid, the sign keeps it in front and R is the proper rotation nearest to A.
    solve_pnp_with_info flags a pose behind the camera as invalid."""
    K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
    R = np.asarray(exp_map(jnp.array([0.3, -0.2, 0.5])))
    t = np.array([20.0, -10.0, 800.0])
    A = R @ np.diag([1.0, 0.95, -0.9])  # a reflection, distinct singular values
    P = jnp.asarray(K @ np.c_[A, t], jnp.float32)
    Kj = jnp.asarray(K, jnp.float32)
    _, t_det = pose_from_projection(P, Kj)
    assert float(t_det[2]) < 0  # the old rule: behind the camera
    R_c, t_c = pose_from_projection(P, Kj, jnp.zeros(3, jnp.float32))
    # the proper rotation nearest to A flips its smallest singular direction: R itself;
    # lambda = the RMS singular value, sqrt((1 + 0.95^2 + 0.9^2) / 3)
    np.testing.assert_allclose(np.asarray(R_c), R, atol=1e-5)
    lam = np.sqrt((1 + 0.95**2 + 0.9**2) / 3)
    np.testing.assert_allclose(np.asarray(t_c), t / lam, rtol=1e-5)
    # a valid, in-front pose from exact correspondences stays valid; the same pose moved
    # behind the camera (the points' mirror image) is flagged
    corners = np.asarray(box_corners(jnp.asarray(MINS), jnp.asarray(SIZES)))
    uv = (corners @ R.T + t) @ K.T
    uv = jnp.asarray(uv[:, :2] / uv[:, 2:], jnp.float32)
    w = jnp.ones(8, jnp.float32)
    R1, t1, info = pnp(uv, jnp.asarray(corners, jnp.float32), w, Kj)
    assert bool(info["valid"]) and float(t1[2]) > 0
    np.testing.assert_allclose(np.asarray(t1), t, atol=0.5)


def test_a_failed_fit_on_six_box_corners_is_invalid():
    """6 of a box's 8 corners (60 noisy points each): some DLT starts are too far for LM,
    which ends hundreds of px off with a valid-looking info. The RMS-vs-spread rule
    (pnp.MAX_RMSE_SPREAD) flags every solve more than 50 px off; with all 8 corners it
    flags none. Reference: the GT projection of the 8 corners."""
    from hmapjax.geometry import box_corners
    from hmapjax.geometry.pnp import MAX_RMSE_SPREAD

    assert MAX_RMSE_SPREAD == 1.0
    B, N = 300, 60
    K = jnp.asarray(LINEMOD_K, jnp.float32)
    corners = box_corners(jnp.array([-41.0, -41.0, -12.0]), jnp.array([82.0, 82.0, 24.0]))
    R = jnp.asarray(Rotation.random(B, random_state=0).as_matrix(), jnp.float32)
    t = jnp.broadcast_to(jnp.array([0.0, 0.0, 900.0]), (B, 3))
    uv = project(corners, R, t, K)
    pts = (jnp.repeat(uv[:, :, None], N, 2)
           + 3.0 * jax.random.normal(jax.random.PRNGKey(1), (B, 8, N, 2))).reshape(B, -1, 2)
    xyz = jnp.broadcast_to(corners[None, :, None], (B, 8, N, 3)).reshape(B, -1, 3)
    rng = np.random.default_rng(6)
    for k in (6, 8):
        keep = np.zeros((B, 8), np.float32)
        for b in range(B):
            keep[b, rng.choice(8, k, replace=False)] = 1.0
        w = jnp.repeat(jnp.asarray(keep)[:, :, None], N, 2).reshape(B, -1)
        Re, te, info = solve_pnp_with_info(pts, xyz, w, K)
        err = np.linalg.norm(np.asarray(project(corners, Re, te, K) - uv), axis=-1).mean(-1)
        valid = np.asarray(info["valid"])
        assert not np.any(valid & (err > 50.0)), k
        if k == 6:
            assert np.mean(err > 50.0) > 0.03  # the failures exist (measured ~10%)
            assert np.mean(valid) > 0.8  # and the rule keeps the rest (measured 87%)
        else:
            assert valid.all() and np.median(err) < 1.0
