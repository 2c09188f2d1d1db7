"""Tests for hmapjax.synth.render against closed forms: ray-plane depth, box faces and the
convex polygon of a box's projected corners (cv2.pointPolygonTest at pixel centres), the
projected area of a sphere (an ellipse: the conic of its tangent cone), occlusion, and
mesh vertices projected by geometry.project.

Compilation dominates on a 2-core CPU, so almost every test renders through one jitted
shape: M = 2 object slots, NF faces each, 96 x 128 pixels (unused slots are absent).
"""

import collections
from functools import partial

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from hmapjax.geometry.camera import crop_intrinsics, project
from hmapjax.synth.render import prepare_mesh, render, stack_meshes

H, W, NF = 96, 128, 4096
K_SMALL = np.array([[150.0, 0.0, 63.5], [0.0, 150.0, 47.5], [0.0, 0.0, 1.0]], np.float32)
K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]],
                np.float32)
LIGHT = np.array([0.3, -0.5, -1.0], np.float32)
TRACES = collections.Counter()


@jax.jit
def _render_small(ms, R, t, K, light, present):
    TRACES["small"] += 1
    return render(ms, R, t, K, H, W, light, ambient=0.3, present=present)


def rend(meshes, Rs, ts, present=None, K=K_SMALL):
    """Render up to 2 meshes (padded to NF faces) in the shared 96x128 shape -> numpy."""
    meshes = list(meshes)
    n = len(meshes)
    Rs, ts = list(Rs), list(ts)
    while len(meshes) < 2:
        meshes.append(meshes[0])
        Rs.append(np.eye(3))
        ts.append(np.zeros(3))
    present = np.arange(2) < n if present is None else np.asarray(present)
    ms = stack_meshes(meshes, num_faces=NF)
    out = _render_small(ms, jnp.asarray(np.stack(Rs), jnp.float32),
                        jnp.asarray(np.stack(ts), jnp.float32), jnp.asarray(K),
                        jnp.asarray(LIGHT), jnp.asarray(present))
    return jax.tree.map(np.asarray, out)


def rot(*euler_deg):
    return Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()


def box_mesh(extents, max_edge=8.0):
    b = trimesh.creation.box(extents=extents)
    return b, prepare_mesh(b.vertices, b.faces, max_edge=max_edge)


def grid_quad(half, n, colors=None, flip=False):
    """A square of side 2 half in the model plane z = 0, as an n x n grid of quads (so no
    subdivision, whose longest edge would be the diagonal) -> RenderMesh."""
    x = np.linspace(-half, half, n + 1)
    xx, yy = np.meshgrid(x, x)
    verts = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], -1)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    a, b, c, d = i, i + 1, i + n + 2, i + n + 1
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])
    faces = faces[:, ::-1] if flip else faces
    col = None if colors is None else np.broadcast_to(colors, (len(verts), len(colors)))
    return prepare_mesh(verts, faces, col, max_edge=np.inf)


def pixel_centres(h, w):
    v, u = np.mgrid[0:h, 0:w]
    return u.astype(np.float64), v.astype(np.float64)


def polygon_distance(points_uv, h, w):
    """Signed distance (px, > 0 inside) of every pixel centre to the convex hull."""
    hull = cv2.convexHull(np.asarray(points_uv, np.float32).reshape(-1, 1, 2))
    u, v = pixel_centres(h, w)
    return np.array([[cv2.pointPolygonTest(hull, (float(uu), float(vv)), True)
                      for uu, vv in zip(ru, rv, strict=True)]
                     for ru, rv in zip(u, v, strict=True)])


def test_plane_depth_facing_and_tilted():
    quad = grid_quad(200.0, 32)  # 2048 faces, 12.5 mm apart: <= 7 px on screen
    u, v = pixel_centres(H, W)
    Kinv = np.linalg.inv(K_SMALL.astype(np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ Kinv.T
    for R, t, full in [(np.eye(3), np.array([0.0, 0.0, 400.0]), True),
                       (rot(35.0, -20.0, 10.0), np.array([10.0, -15.0, 450.0]), False)]:
        out = rend([quad], [R], [t])
        n = R[:, 2]  # plane z = 0 in the model: camera-frame normal R e_z through t
        expect = (n @ t) / (rays @ n)  # ray-plane depth (camera z) at each pixel centre
        hit = out["instance"] == 0
        assert hit.all() if full else hit.mean() > 0.5
        assert out["truncated"] == 0
        np.testing.assert_allclose(out["depth"][hit], expect[hit], rtol=2e-5)


def test_box_face_on_depth_and_silhouette():
    ext = (60.0, 40.0, 30.0)
    b, m = box_mesh(ext)
    t = np.array([5.0, -3.0, 400.0])
    out = rend([m], [np.eye(3)], [t])
    # face-on: the front face (model z = -15) covers the whole silhouette
    inst = out["instance"] == 0
    np.testing.assert_allclose(out["depth"][inst], t[2] - ext[2] / 2, rtol=1e-6)
    assert (out["depth"][~inst] == 0).all()
    # a generic pose: the silhouette of a convex box is the hull of its projected corners
    R, t = rot(25.0, 40.0, -15.0), np.array([-8.0, 6.0, 380.0])
    out = rend([m], [R], [t])
    corners = np.asarray(project(jnp.asarray(b.vertices, jnp.float32), jnp.asarray(R, jnp.float32),
                                 jnp.asarray(t, jnp.float32), jnp.asarray(K_SMALL)))
    dist = polygon_distance(corners, H, W)
    wrong = out["mask_all"][0] != (dist > 0)
    assert wrong.sum() <= 2 and np.all(np.abs(dist[wrong]) < 0.05), dist[wrong]
    assert out["truncated"] == 0
    assert np.array_equal(out["mask_all"][0], out["instance"] == 0)


def sphere_area_px(center, r, K):
    """Area of a sphere's image: the ellipse p^T C p >= 0, C = K^-T (c c^T - (|c|^2-r^2) I)
    K^-1; area = pi |det C| / det(C[:2,:2])^(3/2)."""
    c = np.asarray(center, np.float64)
    Q = np.outer(c, c) - (c @ c - r * r) * np.eye(3)
    Ki = np.linalg.inv(np.asarray(K, np.float64))
    C = Ki.T @ Q @ Ki
    return np.pi * abs(np.linalg.det(C)) / abs(np.linalg.det(C[:2, :2])) ** 1.5


def test_sphere_area():
    r, d = 40.0, 300.0
    f = float(K_SMALL[0, 0])
    on_axis = np.pi * (f * r / np.sqrt(d * d - r * r)) ** 2
    np.testing.assert_allclose(sphere_area_px([0, 0, d], r, K_SMALL), on_axis, rtol=1e-9)
    s = trimesh.creation.icosphere(subdivisions=3, radius=r)  # 1280 faces, inscribed
    m = prepare_mesh(s.vertices, s.faces, max_edge=np.inf)
    for c in ([0.0, 0.0, d], [40.0, -20.0, d]):
        out = rend([m], [rot(10.0, 20.0, 30.0)], [np.asarray(c)])
        area = out["mask_all"][0].sum()
        np.testing.assert_allclose(area, sphere_area_px(c, r, K_SMALL), rtol=0.015)
        assert out["truncated"] == 0


def test_occluder_hides_object():
    back, mb = box_mesh((80.0, 80.0, 20.0))
    front, mf = box_mesh((30.0, 30.0, 30.0))
    Rb, tb = rot(5.0, -5.0, 0.0), np.array([0.0, 0.0, 500.0])
    Rf, tf = rot(20.0, 30.0, 10.0), np.array([5.0, 5.0, 400.0])
    both = rend([mb, mf], [Rb, Rf], [tb, tf])
    alone = rend([mb], [Rb], [tb])
    ma = both["mask_all"]
    assert ma[1].sum() > 150 and (ma[1] & ~ma[0]).sum() == 0  # front one fully over back
    np.testing.assert_array_equal(ma[0], alone["mask_all"][0])  # BOP mask: unoccluded
    np.testing.assert_array_equal(both["instance"] == 1, ma[1])
    np.testing.assert_array_equal(both["instance"] == 0, ma[0] & ~ma[1])  # mask_visib
    hidden = ma[0] & ma[1]
    assert (both["depth"][hidden] < alone["depth"][hidden] - 50.0).all()
    vis = both["instance"] == 0
    np.testing.assert_array_equal(both["depth"][vis], alone["depth"][vis])
    np.testing.assert_array_equal(both["rgb"][vis], alone["rgb"][vis])


def test_projected_vertices_on_silhouette():
    cyl = trimesh.creation.cylinder(radius=25.0, height=60.0, sections=24)
    m = prepare_mesh(cyl.vertices, cyl.faces, max_edge=8.0)
    for R, t in [(rot(60.0, 10.0, 0.0), np.array([10.0, 0.0, 350.0])),
                 (rot(-30.0, 75.0, 20.0), np.array([-20.0, 15.0, 300.0]))]:
        out = rend([m], [R], [t])
        uv = np.asarray(project(jnp.asarray(cyl.vertices, jnp.float32),
                                jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32),
                                jnp.asarray(K_SMALL)))
        ij = np.rint(uv).astype(int)
        assert ((ij >= 0) & (ij < [W, H])).all()
        grown = cv2.dilate(out["mask_all"][0].astype(np.uint8), np.ones((3, 3), np.uint8))
        assert grown[ij[:, 1], ij[:, 0]].all()
        # and the silhouette reaches no further than 1 px beyond the projected hull
        dist = polygon_distance(uv, H, W)
        assert (dist[out["mask_all"][0]] > -1.0).all()


def test_present_false_removes_object():
    _, ma = box_mesh((40.0, 40.0, 40.0))
    _, mb = box_mesh((30.0, 50.0, 20.0))
    Rs = [rot(10.0, 20.0, 30.0), rot(-15.0, 5.0, 45.0)]
    ts = [np.array([-30.0, 0.0, 400.0]), np.array([25.0, 5.0, 380.0])]
    both = rend([ma, mb], Rs, ts)
    assert (both["instance"] == 1).sum() > 100
    gone = rend([ma, mb], Rs, ts, present=[True, False])
    assert not gone["mask_all"][1].any() and not (gone["instance"] == 1).any()
    behind = rend([ma, mb], Rs, [ts[0], np.array([0.0, 0.0, -1000.0])])  # culled
    for k in ("rgb", "depth", "instance"):
        np.testing.assert_array_equal(gone[k], behind[k])
    np.testing.assert_array_equal(gone["mask_all"][0], both["mask_all"][0])


def test_shading_closed_form():
    """A face-on quad with face normal -z (towards the camera): rgb = albedo * (ambient +
    (1 - ambient) * max(0, n . l)) everywhere, and a light from behind gives ambient only."""
    col = np.array([200, 100, 50, 255], np.uint8)
    albedo = np.array([200, 100, 50]) / 255.0
    n_cam = np.array([0.0, 0.0, -1.0])
    for flip in (False, True):  # two-sided: the winding does not matter
        quad = grid_quad(200.0, 32, col, flip=flip)
        out = rend([quad], [np.eye(3)], [np.array([0.0, 0.0, 400.0])])
        lam = max(0.0, float(n_cam @ LIGHT / np.linalg.norm(LIGHT)))
        expect = albedo * (0.3 + 0.7 * lam)
        np.testing.assert_allclose(out["rgb"].reshape(-1, 3),
                                   np.broadcast_to(expect, (H * W, 3)), atol=1e-5)
    ms = stack_meshes([quad], num_faces=NF)
    back = render(ms, jnp.eye(3)[None], jnp.asarray([[0.0, 0.0, 400.0]]), jnp.asarray(K_SMALL),
                  H, W, -jnp.asarray(n_cam, jnp.float32), ambient=0.25)["rgb"]
    np.testing.assert_allclose(np.asarray(back)[5, 7], albedo * 0.25, atol=1e-5)


def test_large_triangles_tiled_or_counted():
    tri_v = np.array([[-25.0, -20.0, 0.0], [28.0, -8.0, 0.0], [0.0, 25.0, 0.0]])
    tri = prepare_mesh(tri_v, np.array([[0, 1, 2]]), max_edge=np.inf)  # one 27 x 23 px triangle
    t = np.array([0.0, 0.0, 300.0])
    uv = tri_v[:, :2] * 150.0 / 300.0 + [63.5, 47.5]
    inside = polygon_distance(uv, H, W) > 1e-3
    out = rend([tri], [np.eye(3)], [t])  # default: 4 x 3 tiles draw it whole
    assert out["truncated"] == 0
    np.testing.assert_array_equal(out["mask_all"][0], inside)
    ms = stack_meshes([tri, tri], num_faces=NF)
    cut = render(ms, jnp.asarray(np.stack([np.eye(3)] * 2), jnp.float32),
                 jnp.asarray(np.stack([t, t]), jnp.float32), jnp.asarray(K_SMALL), H, W,
                 jnp.asarray(LIGHT), present=jnp.array([True, False]), extra_tiles=0.0)
    assert int(cut["truncated"]) == 1
    assert 0 < cut["mask_all"][0].sum() < inside.sum()


def test_vmap_matches_loop_and_traces_once():
    _, m = box_mesh((50.0, 40.0, 30.0))
    ms = stack_meshes([m, m], num_faces=NF)
    rng = np.random.default_rng(0)
    B, S = 4, 48
    R = Rotation.random(2 * B, random_state=1).as_matrix().reshape(B, 2, 3, 3)
    t = np.stack([rng.uniform([-60, -40, 500], [-20, 40, 700], (B, 3)),
                  rng.uniform([20, -40, 500], [60, 40, 700], (B, 3))], 1)
    R, t = jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32)
    boxes = jnp.asarray(np.c_[rng.uniform(200, 260, (B, 2)), rng.uniform(120, 160, (B, 2))],
                        jnp.float32)
    Ks = crop_intrinsics(jnp.asarray(K_LM), boxes, S)
    one = jax.jit(partial(render, height=S, width=S, light_dir=jnp.asarray(LIGHT)))
    many = jax.jit(jax.vmap(partial(render, height=S, width=S, light_dir=jnp.asarray(LIGHT)),
                            in_axes=(None, 0, 0, 0)))
    batched = many(ms, R, t, Ks)
    assert (np.asarray(batched["instance"]) >= 0).sum() > 0.1 * B * S * S
    for b in range(B):
        single = one(ms, R[b], t[b], Ks[b])
        for k in single:
            np.testing.assert_allclose(np.asarray(batched[k][b]), np.asarray(single[k]),
                                       atol=1e-5, err_msg=k)
    assert one._cache_size() == 1 and many._cache_size() == 1
    # the shared small-shape wrapper compiled once across every pose, K and mesh above
    rend([m], [np.eye(3)], [np.array([0.0, 0.0, 400.0])], K=K_SMALL * 1.01)
    assert TRACES["small"] == 1


def test_linemod_frame_worst_case_and_crop():
    """A 238 mm box at 400 mm in a 640x480 LineMOD frame (the closest this project renders)
    with default meshes and extra_tiles: nothing truncated, silhouette = hull of the corners; and
    its 128x128 crop with no extra tiles at all, also untruncated."""
    b = trimesh.creation.box(extents=(180.0, 120.0, 100.0))
    m = prepare_mesh(b.vertices, b.faces)
    ms = stack_meshes([m])
    R = jnp.asarray(rot(30.0, 40.0, 20.0), jnp.float32)[None]
    t = jnp.asarray([[120.0, 30.0, 400.0]], jnp.float32)
    out = render(ms, R, t, jnp.asarray(K_LM), 480, 640, jnp.asarray(LIGHT))
    assert int(out["truncated"]) == 0
    corners = np.asarray(project(jnp.asarray(b.vertices, jnp.float32), R[0], t[0],
                                 jnp.asarray(K_LM)))
    hull = cv2.convexHull(corners.astype(np.float32).reshape(-1, 1, 2))
    mask = np.asarray(out["mask_all"][0])
    expect = np.zeros_like(mask, np.uint8)
    cv2.fillConvexPoly(expect, np.rint(hull[:, 0]).astype(np.int32), 1)
    edge = cv2.dilate(expect, np.ones((3, 3), np.uint8)) != cv2.erode(expect, np.ones((3, 3),
                                                                                     np.uint8))
    assert ((mask != expect.astype(bool)) & ~edge).sum() == 0  # up to boundary pixels
    lo, hi = corners.min(0), corners.max(0)
    side = float((hi - lo).max())
    box = jnp.asarray([*(0.5 * (lo + hi) - side / 2), side, side], jnp.float32)
    crop = render(ms, R, t, crop_intrinsics(jnp.asarray(K_LM), box, 128), 128, 128,
                  jnp.asarray(LIGHT), extra_tiles=0.0)
    assert int(crop["truncated"]) == 0
    assert int(crop["mask_all"].sum()) > 0.3 * 128 * 128
