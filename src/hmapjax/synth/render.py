"""Z-buffer rasteriser in pure jnp, for synthetic BOP scenes and 128x128 training crops.

    m = prepare_mesh(vertices_mm, faces, colors)          # host side, once per object
    ms = stack_meshes([m1, m2, ...])                        # (M, F, ...) padded
    out = render(ms, R, t, K, height, width, light_dir)     # jit; vmap over poses / K
    out["rgb"] (H,W,3) f32 [0,1], out["depth"] (H,W) f32 mm (0 = empty),
    out["instance"] (H,W) i32 (-1 = background, else object index m),
    out["mask_all"] (M,H,W) bool (unoccluded silhouettes), out["truncated"] () i32

Conventions are those of geometry.camera: units mm, R, t map model to camera, pixel
centres at integer coordinates (u right, v down). Pixel (v, u) is covered by a triangle
when its centre (u, v) has barycentrics >= -1e-6 (both orientations: no back-face culling,
so open and inconsistently oriented meshes render; a centre on a shared edge is drawn by
both triangles, which is harmless for a z-buffer). Triangles with a vertex closer than
NEAR_MM to the camera plane are dropped (no clipping; this project never needs it).

Algorithm (DESIGN.md, "Measured on this machine"). Testing every pixel against every
triangle costs H*W*F; instead each triangle tests a fixed T x T tile of pixel centres
starting at the first pixel centre of its screen bounding box, so the work is F*T*T
whatever the image size. Depth is the perspective-correct camera z (1/z interpolated
linearly in screen space: exact for planar triangles, i.e. the ray-plane depth). Two
scatters resolve visibility:
  1. `.at[].min()` of every candidate's z into a per-object buffer (M*H*W): its min over
     M is the z-buffer, and `isfinite` of each object's own buffer is its unoccluded
     silhouette `mask_all` (BOP's `mask`) at no extra cost (the same number of updates,
     only a bigger buffer);
  2. `.at[].min()` of the triangle id over the candidates whose z equals the z-buffer (ties
     to the lowest id), then one gather per pixel of the winner's attributes.
`instance == m` is BOP's `mask_visib`.

Large triangles. A triangle whose pixel-centre box is wider or taller than one tile would
be cut. Two defences, and a count:
  * prepare_mesh subdivides by longest-edge bisection to a max edge length, by default
    diameter / 32. In a 128x128 object crop the window spans about the object's diameter,
    so an edge of L mm covers about 128 * L / diameter px, times ~1.45 for the near side of
    a 250 mm object at 400 mm and ~1.15 for the depth term off the optical axis
    (|u - cx| <= 320 at fx = 572): 4 * 1.67 = 6.7 px < 8, so crops fit the 8 px tile.
  * render gives a triangle whose clipped box spans nx x ny tiles nx*ny - 1 extra 8x8 tiles,
    from a static pool of `extra_tiles * M * F` slots (cumsum + cummax packing; default
    0.5). Full 640x480 LineMOD frames need it: the same diameter / 32 edges of a 250 mm
    object at 400 mm cover up to ~17 px, and the extra tiles such a frame needs were at most
    0.36 * F (box, sphere, cylinder; a typical 600-1000 mm view needs ~0). The pool costs in
    proportion (0.5: +50% candidates); crops can pass extra_tiles=0 (one slot). Tried and
    dropped: bins of 8, 16 and 32 px tiles with static capacities (3x the work of one
    bin for the same frames: a 16 px tile tests 4x the pixels even for a 9 px triangle).
  * `out["truncated"]` counts the drawn triangles that lost tiles because the pool was full
    (they are drawn in part, never silently). It is 0 in every case the tests and the
    benchmark render; a scene generator should check it and raise extra_tiles or lower
    max_edge when it is not.
Speed: benchmarks/bench_render.py times crops, frames and scenes against an OpenCV
fillConvexPoly painter's loop and the all-pixels x all-triangles jnp test (its docstring
and docs/results.md have the numbers).

Shading: albedo * (ambient + (1 - ambient) * max(0, n . l)), l = light_dir normalised (the
direction from the surface towards the light, camera frame). Albedo is the per-vertex
colour. n is the face normal (faceted, the default: exact) or the vertex normal
(prepare_mesh(smooth=True): Gouraud, the shade is computed per corner and interpolated),
rotated to the camera frame and flipped to the side facing the camera (two-sided: meshes
need not be watertight or consistently oriented). The shaded corner colours are
interpolated perspective-correctly. Background pixels are 0 in rgb and depth.
"""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

NEAR_MM = 1.0
EDGE_DIVISOR = 32.0  # default max edge = diameter / EDGE_DIVISOR (module docstring)
TILE = 8  # pixels; module docstring, "Large triangles"
EXTRA_TILES = 0.5  # slots for triangles' 2nd, 3rd, ... tiles, as a fraction of all M*F faces
_BARY_EPS = 1e-6


class RenderMesh(NamedTuple):
    """Triangle soup, one row per face (corners unshared so colours and normals can be
    discontinuous). A pytree of jnp arrays; stack_meshes adds a leading object axis M.

    xyz (...,F,3,3) float32 model coordinates (mm) of the 3 corners;
    rgb (...,F,3,3) float32 albedo in [0, 1] per corner;
    normal (...,F,3,3) float32 unit shading normal per corner (model frame);
    valid (...,F) bool, False for padding faces.
    """

    xyz: jax.Array
    rgb: jax.Array
    normal: jax.Array
    valid: jax.Array


def _diameter(v):
    """Largest distance between two vertices (over the convex hull's vertices)."""
    if len(v) < 2:
        return 0.0
    try:
        hull = trimesh.convex.convex_hull(v).vertices
    except Exception:  # noqa: BLE001 - flat or degenerate point sets: fall back to all
        hull = v
    hull = hull[:4000]
    d2 = ((hull[:, None, :] - hull[None, :, :]) ** 2).sum(-1)
    return float(np.sqrt(d2.max()))


def _bisect_to_size(corners, max_edge, max_faces=4_000_000):
    """Split every triangle at the midpoint of its longest edge until no edge is longer than
    max_edge. corners (F,3,3) -> (F',3,3) and the source face of each (F',).

    Unlike trimesh.remesh.subdivide_to_size (every edge of a too-long face halved: 4
    similar children, so a 110 x 7 mm cylinder side stays a sliver and costs 1024 faces),
    longest-edge bisection makes triangles roughly isotropic and needs ~2-4x fewer faces.
    Neighbours are split independently, so T-junctions appear; the midpoint lies on the
    neighbour's edge, which at pixel-centre sampling leaves no gaps (as for trimesh's).
    """
    src = np.arange(len(corners))
    done_c, done_s = [], []
    while len(corners):
        edge = np.linalg.norm(corners[:, [1, 2, 0]] - corners, axis=-1)  # edge k: k -> k+1
        big = edge.max(-1) > max_edge
        done_c.append(corners[~big])
        done_s.append(src[~big])
        corners, src, edge = corners[big], src[big], edge[big]
        if sum(len(c) for c in done_c) + 2 * len(corners) > max_faces:
            raise ValueError(f"subdividing to max_edge={max_edge:.3g} mm needs more than "
                             f"{max_faces} faces")
        k = edge.argmax(-1)
        order = (k[:, None] + np.arange(3)) % 3
        a, b, c = (np.take_along_axis(corners, order[:, :, None], 1)[:, i] for i in range(3))
        mid = 0.5 * (a + b)
        corners = np.concatenate([np.stack([a, mid, c], 1), np.stack([mid, b, c], 1)])
        src = np.concatenate([src, src])
    return np.concatenate(done_c), np.concatenate(done_s)


def _barycentric(p, a, b, c):
    """Barycentrics of points p (...,3) in triangles a, b, c (...,3), least squares."""
    e1, e2, d = b - a, c - a, p - a
    d11, d12, d22 = (e1 * e1).sum(-1), (e1 * e2).sum(-1), (e2 * e2).sum(-1)
    d1, d2 = (d * e1).sum(-1), (d * e2).sum(-1)
    den = d11 * d22 - d12 * d12
    den = np.where(np.abs(den) > 0, den, 1.0)
    w1 = (d22 * d1 - d12 * d2) / den
    w2 = (d11 * d2 - d12 * d1) / den
    return np.stack([1.0 - w1 - w2, w1, w2], -1)


def prepare_mesh(vertices, faces, colors=None, *, max_edge=None, num_faces=None,
                 smooth=False, default_color=(180, 180, 180)):
    """Host-side preprocessing of one mesh into a RenderMesh.

    vertices (V,3) mm, faces (F,3) int, colors (V,3|4) uint8 (or float in [0, 1]) or None
    (default_color everywhere). max_edge: subdivide until no edge is longer (mm); None:
    diameter / EDGE_DIVISOR (fits the 8 px tile in 128x128 object crops, module
    docstring); np.inf or 0: no subdivision. num_faces: pad (with valid=False faces) to
    this static count so that differently sized meshes share one compiled render; a
    ValueError if the subdivided mesh has more. smooth: interpolate vertex normals (the
    original mesh's, area-weighted by trimesh) instead of flat face normals.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
        raise ValueError(f"vertices must be finite (V,3), got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer (F,3), got {f.dtype} {f.shape}")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices must be in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    if colors is None:
        col = np.broadcast_to(np.asarray(default_color, np.float64) / 255.0, (len(v), 3))
    else:
        c = np.asarray(colors)
        if c.ndim != 2 or c.shape[0] != len(v) or c.shape[1] not in (3, 4):
            raise ValueError(f"colors must be (V,3) or (V,4) with V={len(v)}, got {c.shape}")
        col = c[:, :3].astype(np.float64)
        col = col / 255.0 if np.issubdtype(c.dtype, np.integer) else col
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn = fn / np.maximum(np.linalg.norm(fn, axis=-1, keepdims=True), 1e-30)
    if smooth:
        vn = np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals, np.float64)
    if max_edge is None:
        max_edge = _diameter(v) / EDGE_DIVISOR
    if len(f) and np.isfinite(max_edge) and max_edge > 0:
        corners, src = _bisect_to_size(tri, max_edge)
    else:
        corners, src = tri, np.arange(len(f))
    s = f[src]  # (F',3) source vertex ids of each new face
    bary = _barycentric(corners, v[s][:, None, 0], v[s][:, None, 1], v[s][:, None, 2])
    rgb = np.clip(np.einsum("fij,fjc->fic", bary, col[s]), 0.0, 1.0)
    if smooth:
        nrm = np.einsum("fij,fjc->fic", bary, vn[s])
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-30)
    else:
        nrm = np.repeat(fn[src][:, None, :], 3, axis=1)
    n = len(corners)
    total = n if num_faces is None else int(num_faces)
    if total < n:
        raise ValueError(f"mesh has {n} faces after subdivision (max_edge={max_edge:.3g} mm),"
                         f" more than num_faces={total}")
    pad = ((0, total - n), (0, 0), (0, 0))
    return RenderMesh(
        xyz=jnp.asarray(np.pad(corners, pad), jnp.float32),
        rgb=jnp.asarray(np.pad(rgb, pad), jnp.float32),
        normal=jnp.asarray(np.pad(nrm, pad), jnp.float32),
        valid=jnp.asarray(np.arange(total) < n),
    )


def stack_meshes(meshes, num_faces=None):
    """Stack RenderMeshes along a new leading object axis M, padding faces to the largest
    count (or to num_faces, static across scenes). -> RenderMesh with (M,F,...) arrays."""
    meshes = list(meshes)
    if not meshes:
        raise ValueError("stack_meshes needs at least one mesh")
    most = max(m.valid.shape[0] for m in meshes)
    total = most if num_faces is None else int(num_faces)
    if total < most:
        raise ValueError(f"a mesh has {most} faces, more than num_faces={total}")

    def pad(a):
        return jnp.pad(a, [(0, total - a.shape[0])] + [(0, 0)] * (a.ndim - 1))

    return RenderMesh(*(jnp.stack([pad(getattr(m, k)) for m in meshes])
                        for k in RenderMesh._fields))


def _rot(R, x):
    """R (M,3,3) applied to x (M,F,3,3) along the last axis, as fused multiply-adds (XLA:CPU
    runs small batched matmuls slowly, DESIGN.md)."""
    return jnp.stack([sum(R[:, None, None, i, j] * x[..., j] for j in range(3))
                      for i in range(3)], -1)


@partial(jax.jit, static_argnames=("height", "width", "tile", "extra_tiles"))
def render(meshes, R, t, K, height, width, light_dir, ambient=0.3, present=None, *,
           tile=TILE, extra_tiles=EXTRA_TILES):
    """Render M objects into one H x W frame with exact mutual occlusion.

    meshes: RenderMesh with (M,F,...) arrays (stack_meshes; an unstacked (F,...) mesh is
    treated as M = 1, then R (3,3) and t (3,) may be unbatched). R (M,3,3), t (M,3) model
    -> camera, mm. K (3,3). height, width static ints. light_dir (3,) towards the light,
    camera frame. ambient scalar in [0, 1]. present (M,) bool or None (all drawn): absent
    objects are not drawn (one compile for scenes with fewer objects). tile (px) and
    extra_tiles (slots for big triangles' further tiles, as a fraction of M*F) are static
    (module docstring, "Large triangles"). Everything but height, width, tile, extra_tiles
    is traced, so one compile serves every pose, K, light and mesh of the same shapes.

    -> dict(rgb (H,W,3) float32 in [0,1], depth (H,W) float32 camera z in mm (0 empty),
    instance (H,W) int32 (-1 background), mask_all (M,H,W) bool (each object's own
    unoccluded silhouette), truncated () int32 (triangles drawn in part: pool full)).
    """
    if meshes.xyz.ndim == 3:
        meshes = jax.tree.map(lambda a: a[None], meshes)
    R = jnp.reshape(R, (-1, 3, 3))
    t = jnp.reshape(t, (-1, 3))
    M, F = meshes.valid.shape
    H, W = height, width
    N = M * F
    f32 = jnp.float32
    if tile < 1 or extra_tiles < 0:
        raise ValueError(f"need tile >= 1 and extra_tiles >= 0, got {tile}, {extra_tiles}")
    present = jnp.ones((M,), bool) if present is None else jnp.asarray(present, bool)
    K = jnp.asarray(K, f32)

    cam = _rot(R, meshes.xyz) + t[:, None, None, :]  # (M,F,3,3)
    x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
    zs = jnp.where(z > NEAR_MM, z, 1.0)
    u = (K[0, 0] * x + K[0, 1] * y) / zs + K[0, 2]
    v = K[1, 1] * y / zs + K[1, 2]
    u, v, z = (a.reshape(N, 3) for a in (u, v, z))
    (u0, u1, u2), (v0, v1, v2) = u.T, v.T
    area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
    ok = (meshes.valid & present[:, None]).reshape(N)
    ok &= jnp.all(z > NEAR_MM, -1) & (jnp.abs(area) > 1e-12)
    ok &= jnp.all(jnp.isfinite(u) & jnp.isfinite(v), -1)
    # First pixel centre of the (image-clipped) bounding box and the extent it needs.
    us = jnp.clip(jnp.ceil(u.min(-1)), -1.0, float(W)).astype(jnp.int32)
    vs = jnp.clip(jnp.ceil(v.min(-1)), -1.0, float(H)).astype(jnp.int32)
    us, vs = jnp.maximum(us, 0), jnp.maximum(vs, 0)
    ue = jnp.clip(jnp.floor(u.max(-1)), -1.0, float(W - 1)).astype(jnp.int32)
    ve = jnp.clip(jnp.floor(v.max(-1)), -1.0, float(H - 1)).astype(jnp.int32)
    ok &= (ue >= us) & (ve >= vs)
    # Edge functions b_i(p) = (A_i p_u + B_i p_v + C_i) / area, relative to the tile origin.
    inv_area = 1.0 / jnp.where(ok, area, 1.0)
    pu, pv = us.astype(f32), vs.astype(f32)
    e_a = jnp.stack([v1 - v2, v2 - v0, v0 - v1], -1) * inv_area[:, None]  # d b / d u
    e_b = jnp.stack([u2 - u1, u0 - u2, u1 - u0], -1) * inv_area[:, None]  # d b / d v
    e_c = jnp.stack([(u1 - pu) * (v2 - pv) - (u2 - pu) * (v1 - pv),
                     (u2 - pu) * (v0 - pv) - (u0 - pu) * (v2 - pv),
                     (u0 - pu) * (v1 - pv) - (u1 - pu) * (v0 - pv)], -1) * inv_area[:, None]
    inv_z = 1.0 / jnp.where(ok[:, None], z, 1.0)

    # Tile jobs: every triangle gets its first T x T tile (job i = triangle i); a triangle
    # whose clipped box spans nx x ny tiles also needs nx*ny - 1 extra jobs, packed into
    # E static slots (cumsum + searchsorted); those beyond E are not drawn (counted).
    T = tile
    nx = jnp.maximum((ue - us) // T + 1, 1)
    ny = jnp.maximum((ve - vs) // T + 1, 1)
    extra = jnp.where(ok, nx * ny - 1, 0)
    # at least one slot: with none, XLA:CPU fused the identity job map into a 3x slower
    # program
    E = max(1, int(np.ceil(extra_tiles * N)))
    cum = jnp.cumsum(extra)
    j = jnp.arange(E, dtype=cum.dtype)
    # the triangle of extra job j: written at its first job, carried forward by cummax
    # (a scatter and a scan, unlike searchsorted cheap under vmap too)
    first = jnp.where(extra > 0, cum - extra, E)
    jt = jnp.zeros((E,), jnp.int32).at[first].max(jnp.arange(N, dtype=jnp.int32), mode="drop")
    jt = jax.lax.cummax(jt)
    sub = j - (cum[jt] - extra[jt]) + 1  # tile index within its triangle, 1..nx*ny-1
    job_tri = jnp.concatenate([jnp.arange(N, dtype=jnp.int32), jt])
    job_ok = jnp.concatenate([ok, j < cum[-1]])
    job_sub = jnp.concatenate([jnp.zeros((N,), sub.dtype), sub])
    truncated = jnp.sum(ok & (cum > E)).astype(jnp.int32)
    off_u = (job_sub % nx[job_tri]) * T  # tile origin relative to (us, vs), pixels
    off_v = (job_sub // nx[job_tri]) * T

    d = jnp.arange(T, dtype=jnp.int32)
    du = off_u[:, None, None] + d[None, None, :]  # (J,T,T) relative to (us, vs)
    dv = off_v[:, None, None] + d[None, :, None]
    ea, eb, ec, iz3 = e_a[job_tri], e_b[job_tri], e_c[job_tri], inv_z[job_tri]
    duf, dvf = du.astype(f32), dv.astype(f32)
    bc = [ec[:, None, None, i] + ea[:, None, None, i] * duf + eb[:, None, None, i] * dvf
          for i in range(3)]
    iz = sum(bc[i] * iz3[:, None, None, i] for i in range(3))
    pxu = us[job_tri][:, None, None] + du
    pxv = vs[job_tri][:, None, None] + dv
    inside = (job_ok[:, None, None] & (bc[0] >= -_BARY_EPS) & (bc[1] >= -_BARY_EPS)
              & (bc[2] >= -_BARY_EPS) & (iz > 0) & (pxu <= ue[job_tri][:, None, None])
              & (pxv <= ve[job_tri][:, None, None]))
    obj = (job_tri // F)[:, None, None]
    pix = jnp.where(inside, obj * (H * W) + pxv * W + pxu, M * H * W).reshape(-1)
    zc = jnp.where(inside, 1.0 / jnp.where(inside, iz, 1.0), jnp.inf).reshape(-1)
    tid = jnp.broadcast_to(job_tri[:, None, None], inside.shape).reshape(-1)

    # materialise the candidates once: fused into the scatters, XLA:CPU recomputed them
    pix, zc = jax.lax.optimization_barrier((pix, zc))
    zobj = jnp.full((M * H * W,), jnp.inf, f32).at[pix].min(zc, mode="drop")
    zobj = zobj.reshape(M, H * W)
    zbuf = zobj.min(0)
    hw = pix % (H * W)
    won = (pix < M * H * W) & (zc == zbuf[hw])
    win = jnp.full((H * W,), N, jnp.int32).at[jnp.where(won, hw, H * W)].min(
        tid.astype(jnp.int32), mode="drop")
    hit = win < N
    w = jnp.where(hit, win, 0)

    # Shade the winners.
    nrm = _rot(R, meshes.normal).reshape(N, 3, 3)  # camera frame, per corner
    cw = cam.reshape(N, 3, 3)
    g = jnp.cross(cw[:, 1] - cw[:, 0], cw[:, 2] - cw[:, 0])
    # the geometric normal decides which side faces the camera (camera at the origin);
    # shading normals are flipped to that side: two-sided lighting
    g = jnp.where(jnp.sum(g * cw[:, 0], -1, keepdims=True) > 0, -g, g)
    nrm = jnp.where(jnp.sum(nrm * g[:, None, :], -1, keepdims=True) < 0, -nrm, nrm)
    # Lambert per corner (Gouraud: exact for the default flat normals; for smooth normals
    # the shade, not the normal, is interpolated), premultiplied into the corner colours.
    ld = jnp.asarray(light_dir, f32)
    ld = ld / jnp.maximum(jnp.linalg.norm(ld), 1e-12)
    ambient = jnp.asarray(ambient, f32)
    ndotl = jnp.sum(nrm * ld, -1) * jax.lax.rsqrt(jnp.maximum(jnp.sum(nrm * nrm, -1), 1e-24))
    shaded = meshes.rgb.reshape(N, 3, 3) * (ambient + (1.0 - ambient)
                                            * jnp.maximum(ndotl, 0.0))[..., None]
    # b_i / z_i is linear in the pixel (u, v): p_i = c_i + a_i u + b_i v (absolute pixel
    # coordinates: fine for shading; coverage above uses the exact tile-relative form)
    ca = e_a * inv_z
    cb = e_b * inv_z
    cc = (e_c - e_a * pu[:, None] - e_b * pv[:, None]) * inv_z
    # One gather of an (18, N) structure-of-arrays table -> (18, H*W): each per-pixel
    # quantity is then a contiguous vector; the gather dominates the per-pixel cost, so
    # the table is kept small. The barrier keeps the table's producers out of the gather
    # fusion, where XLA:CPU recomputed them per pixel (2x slower).
    table = jnp.concatenate([ca.T, cb.T, cc.T, shaded.reshape(N, 9).T], 0)
    tab = jax.lax.optimization_barrier(table)[:, w]
    q = jnp.arange(H * W, dtype=jnp.int32)
    pu_, pv_ = (q % W).astype(f32), (q // W).astype(f32)
    pc = [tab[6 + i] + tab[i] * pu_ + tab[3 + i] * pv_ for i in range(3)]
    norm = 1.0 / (pc[0] + pc[1] + pc[2])
    rgb = jnp.stack([jnp.where(hit, jnp.clip(norm * sum(pc[i] * tab[9 + 3 * i + c]
                                                        for i in range(3)), 0.0, 1.0), 0.0)
                     for c in range(3)], -1)
    obj = w // F
    return dict(
        rgb=rgb.reshape(H, W, 3),
        depth=jnp.where(hit, zbuf, 0.0).reshape(H, W),
        instance=jnp.where(hit, obj, -1).astype(jnp.int32).reshape(H, W),
        mask_all=jnp.isfinite(zobj).reshape(M, H, W),
        truncated=truncated,
    )
