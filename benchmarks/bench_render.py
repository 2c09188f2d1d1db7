"""The jnp z-buffer rasteriser (hmapjax.synth.render) against plain references, in one run.

    python benchmarks/bench_render.py                 # B=64 crops, 5 rounds
    python benchmarks/bench_render.py --batch 16 --rounds 3 --naive   # + the naive jnp test

Cases: 128x128 object crops (a vmapped batch, K per crop from geometry.crop_intrinsics) of
one 5120-face icosphere (diameter 100 mm, LineMOD camera, 600-1000 mm); 640x480 LineMOD
frames of that mesh and of a 5-object scene (sphere, box, cylinder, capsule, cone, default
prepare_mesh subdivision). Peers, measured in the same run: an OpenCV painter's algorithm
(faces sorted far to near, cv2.fillConvexPoly per face in a Python loop, flat colour, no
depth buffer: a lower bound on what a Python-loop rasteriser costs) on the same crops and
frames, and with --naive the all-pixels x all-triangles jnp depth test (lax.map over chunks
of triangles) on one crop (depth only). Times are medians over rounds that interleave the methods;
arrays are jit arguments. Ratio = peer time / method time (> 1: faster than the peer).
"""

import argparse
import time
from functools import partial

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from hmapjax.geometry.camera import crop_intrinsics, project
from hmapjax.synth.render import EXTRA_TILES, prepare_mesh, render, stack_meshes

K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]],
                np.float32)
LIGHT = np.array([0.3, -0.5, -1.0], np.float32)
S = 128


def poses(rng, n, lo=600.0, hi=1000.0, spread=0.25):
    R = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix().astype(np.float32)
    z = rng.uniform(lo, hi, n)
    xy = rng.uniform(-spread, spread, (n, 2)) * z[:, None]
    return R, np.c_[xy, z].astype(np.float32)


def crop_boxes(verts, R, t):
    uv = np.asarray(project(jnp.asarray(verts, jnp.float32), jnp.asarray(R), jnp.asarray(t),
                            jnp.asarray(K_LM)))
    lo, hi = uv.min(-2), uv.max(-2)
    side = (hi - lo).max(-1, keepdims=True) * 1.1
    return np.c_[0.5 * (lo + hi) - side / 2, side, side].astype(np.float32)


def painter(xyz, rgb, R, t, K, h, w):
    """Flat-shaded painter's algorithm with OpenCV: xyz (M,F,3,3) numpy -> (h,w,3) uint8."""
    img = np.zeros((h, w, 3), np.uint8)
    cam = np.einsum("mij,mfcj->mfci", R, xyz) + t[:, None, None, :]
    uv = cam @ K.T
    uv = uv[..., :2] / uv[..., 2:3]
    cam, uv = cam.reshape(-1, 3, 3), uv.reshape(-1, 3, 2)
    col = (rgb.reshape(-1, 3, 3).mean(1) * 255).astype(np.uint8).tolist()
    pts = np.rint(uv * 16).astype(np.int32)  # 4 fractional bits
    for f in np.argsort(-cam[..., 2].mean(-1)):
        cv2.fillConvexPoly(img, pts[f], col[f], lineType=cv2.LINE_8, shift=4)
    return img


def naive_depth(xyz, R, t, K, h, w, chunk=256):
    """Every pixel centre against every triangle, min depth (the DESIGN.md reference)."""
    cam = jnp.einsum("ij,fcj->fci", R, xyz) + t
    uvw = jnp.einsum("ij,fcj->fci", K, cam)
    u, v, z = uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2], cam[..., 2]
    F = xyz.shape[0]
    pad = (-F) % chunk
    u, v, z = (jnp.pad(a, ((0, pad), (0, 0)), constant_values=1.0) for a in (u, v, z))
    ok = jnp.arange(F + pad) < F
    py, px = jnp.mgrid[0:h, 0:w]
    px, py = px.reshape(-1).astype(jnp.float32), py.reshape(-1).astype(jnp.float32)

    def one(args):
        u, v, z, ok = args  # (chunk,3)
        (u0, u1, u2), (v0, v1, v2) = u.T[..., None], v.T[..., None]
        area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
        b0 = ((u1 - px) * (v2 - py) - (u2 - px) * (v1 - py)) / area
        b1 = ((u2 - px) * (v0 - py) - (u0 - px) * (v2 - py)) / area
        b2 = 1.0 - b0 - b1
        inside = ok[:, None] & (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
        iz = b0 / z[:, 0, None] + b1 / z[:, 1, None] + b2 / z[:, 2, None]
        return jnp.where(inside, 1.0 / iz, jnp.inf).min(0)

    parts = jax.lax.map(one, tuple(a.reshape(-1, chunk, *a.shape[1:]) for a in (u, v, z, ok)))
    return parts.min(0).reshape(h, w)


def block(x):
    return jax.block_until_ready(x)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=64, help="crops per vmapped call")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--naive", action="store_true", help="also time the naive jnp test")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    B = args.batch

    sph = trimesh.creation.icosphere(subdivisions=4, radius=50.0)
    m = prepare_mesh(sph.vertices, sph.faces, max_edge=np.inf)
    one = stack_meshes([m])
    objs = [sph, trimesh.creation.box(extents=(90.0, 60.0, 40.0)),
            trimesh.creation.cylinder(radius=35.0, height=110.0, sections=32),
            trimesh.creation.capsule(height=80.0, radius=25.0),
            trimesh.creation.cone(radius=40.0, height=90.0, sections=32)]
    colors = rng.integers(60, 255, (5, 3))
    scene = stack_meshes([prepare_mesh(o.vertices, o.faces,
                                       np.broadcast_to(c, (len(o.vertices), 3)).astype(np.uint8))
                          for o, c in zip(objs, colors, strict=True)])
    Rc, tc = poses(rng, B)
    boxes = crop_boxes(sph.vertices, Rc, tc)
    Kc = np.asarray(crop_intrinsics(jnp.asarray(K_LM), jnp.asarray(boxes), S))
    Rf, tf = poses(rng, 1)
    Rs, ts = poses(rng, 5, 700.0, 1000.0, spread=0.3)
    light = jnp.asarray(LIGHT)

    def crops_fn(extra):
        def f(ms, R, t, K, light):
            return render(ms, R, t, K, S, S, light, extra_tiles=extra)
        return jax.jit(jax.vmap(f, in_axes=(None, 0, 0, 0, None)))

    frame = jax.jit(partial(render, height=480, width=640))
    crops_lean, crops_default = crops_fn(0.0), crops_fn(EXTRA_TILES)
    jc = (jnp.asarray(Rc[:, None]), jnp.asarray(tc[:, None]), jnp.asarray(Kc))
    np_one = (np.asarray(one.xyz), np.asarray(one.rgb))
    np_scene = (np.asarray(scene.xyz), np.asarray(scene.rgb))

    methods = {  # name -> (thunk, items per call, case)
        "render, extra_tiles=0": (lambda: crops_lean(one, *jc, light), B, "crop"),
        f"render, extra_tiles={EXTRA_TILES}": (lambda: crops_default(one, *jc, light), B,
                                               "crop"),
        "OpenCV painter loop": (lambda: [painter(*np_one, Rc[b:b + 1], tc[b:b + 1], Kc[b], S, S)
                                         for b in range(B)], B, "crop"),
        "render 640x480, 1 mesh": (lambda: frame(one, jnp.asarray(Rf), jnp.asarray(tf),
                                                 jnp.asarray(K_LM), light_dir=light), 1, "frame1"),
        "OpenCV painter, 1 mesh": (lambda: painter(*np_one, Rf, tf, K_LM, 480, 640), 1,
                                   "frame1"),
        "render 640x480, 5 objects": (lambda: frame(scene, jnp.asarray(Rs), jnp.asarray(ts),
                                                    jnp.asarray(K_LM), light_dir=light), 1,
                                      "frame5"),
        "OpenCV painter, 5 objects": (lambda: painter(*np_scene, Rs, ts, K_LM, 480, 640), 1,
                                      "frame5"),
    }
    if args.naive:
        nd = jax.jit(partial(naive_depth, h=S, w=S))
        nargs = (one.xyz[0], jnp.asarray(Rc[0]), jnp.asarray(tc[0]), jnp.asarray(Kc[0]))
        methods["naive all-pixels x all-faces"] = (lambda: nd(*nargs), 1, "crop")

    outs = {name: block(fn()) for name, (fn, _, _) in methods.items()}  # compile + warm up
    times = {name: [] for name in methods}
    for _ in range(args.rounds):
        for name, (fn, _, _) in methods.items():
            t0 = time.perf_counter()
            block(fn())
            times[name].append(time.perf_counter() - t0)

    print(f"jax {jax.__version__}, {jax.devices()[0].platform}; crops: B={B} x {S}x{S}, "
          f"{m.valid.shape[0]} faces; 5-object scene: {scene.valid.size} faces (padded); "
          f"median of {args.rounds} rounds")
    print("truncated triangles: crops, extra_tiles=0: "
          f"{int(outs['render, extra_tiles=0']['truncated'].sum())}, frame "
          f"{int(outs['render 640x480, 1 mesh']['truncated'])}, scene "
          f"{int(outs['render 640x480, 5 objects']['truncated'])}")
    peers = {"crop": "OpenCV painter loop", "frame1": "OpenCV painter, 1 mesh",
             "frame5": "OpenCV painter, 5 objects"}
    naive = "naive all-pixels x all-faces"
    print(f"{'method':34s} {'ms/call':>9s} {'items/s':>9s} {'vs peer':>8s} {'vs naive':>9s}")
    for name, (_, n, case) in methods.items():
        ms = 1e3 * float(np.median(times[name]))
        per_item = ms / n
        peer = peers[case]
        peer_item = 1e3 * float(np.median(times[peer])) / methods[peer][1]
        ratio = "" if name == peer else f"{peer_item / per_item:7.2f}x"
        vs_naive = ""
        if case == "crop" and naive in times and name != naive:
            vs_naive = f"{1e3 * float(np.median(times[naive])) / per_item:8.2f}x"
        print(f"{name:34s} {ms:9.1f} {1e3 / per_item:9.1f} {ratio:>8s} {vs_naive:>9s}")


if __name__ == "__main__":
    main()
