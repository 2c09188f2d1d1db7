"""Object symmetries and the canonical pose of a symmetric object.

A symmetric object (BOP's ``symmetries_discrete`` / ``symmetries_continuous``) looks the
same in the poses (R S, R o + t) for every symmetry (S, o) of its model, so an image cannot
tell which of them its annotation gives. Corner targets made from the raw GT pose then ask
stage 1 to put the same corner label at different places for the same appearance, and it
learns their average. The rule here, as the literature resolves it (Pix2Pose, Park et al.
ICCV 2019, maps each GT rotation to its symmetric equivalent closest to the identity; BB8,
Rad & Lepetit ICCV 2017, restricts the rotation range), is one representative per
appearance:

    the canonical pose is the equivalent whose rotation *as seen in the window* is closest
    to the identity: the largest trace(Q R S_k), Q = Rz(phi) R_ray^T.

R_ray turns the optical axis onto the ray through the object's origin (t), so R_ray^T R is
the allocentric rotation, which fixes the appearance wherever in the frame the object is;
Rz(phi) is the window's in-plane rotation (the angle of the image -> window affine's linear
part), so a training crop rotated in the image plane gets the canonical labels of what it
shows. It is a function of the appearance's class (every equivalent of a pose gives the
same canonical pose), continuous except where two equivalents tie, which for a discrete
symmetry is unavoidable (the eggbox's targets flip there). A continuous symmetry is
discretised as BOP's toolkit does (``misc.get_symmetry_transformations``), into
CONTINUOUS_STEPS rotations about its axis.

Pure jnp (canonical_pose is jit/vmap-safe, any leading batch shape); symmetry_transforms is
host-side numpy, since the transforms are a model's static data.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from hmapjax.geometry.linalg import matmul

CONTINUOUS_STEPS = 360
"""Rotations a continuous symmetry is discretised into (1 degree apart): a box corner at
radius r moves at most r * pi / 360 between neighbours, under 0.5 mm for the objects here
(r < 120 mm), which is well under a pixel at their distances."""


def symmetry_transforms(discrete=(), continuous=(), steps: int = CONTINUOUS_STEPS):
    """The symmetries of a model as (R (M,3,3), t (M,3)) float64, the identity first:
    x -> R x + t maps the model onto itself. discrete: (K,4,4) model-frame transforms
    (models_info's symmetries_discrete, t in mm); continuous: dicts of ``axis`` (3,) and
    ``offset`` (3,) mm (a rotation about the axis through the offset), discretised into
    `steps` rotations. All products of a continuous and a discrete one, as BOP's toolkit
    (M = (K + 1) * steps with a continuous symmetry, K + 1 without; an asymmetric model
    gives the identity alone)."""
    disc = [(np.eye(3), np.zeros(3))]
    for T in np.asarray(discrete, np.float64).reshape(-1, 4, 4):
        disc.append((T[:3, :3], T[:3, 3]))
    cont = [(np.eye(3), np.zeros(3))]
    for s in continuous:
        axis = np.asarray(s["axis"], np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(s.get("offset", np.zeros(3)), np.float64)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        for a in 2 * np.pi * np.arange(1, steps) / steps:
            R = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
            cont.append((R, offset - R @ offset))
    Rs, ts = [], []
    for Rd, td in disc:
        for Rc, tc in cont:
            Rs.append(Rc @ Rd)
            ts.append(Rc @ td + tc)
    return np.stack(Rs), np.stack(ts)


def ray_rotation(t):
    """(...,3) -> (...,3,3): the smallest rotation taking the optical axis (0, 0, 1) to the
    direction of t (t_z > 0; the identity on the axis)."""
    r = t / jnp.linalg.norm(t, axis=-1, keepdims=True)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    k = 1.0 / (1.0 + z)  # Rodrigues for the axis e_z x r, in closed form
    return jnp.stack([
        jnp.stack([1 - k * x * x, -k * x * y, x], -1),
        jnp.stack([-k * x * y, 1 - k * y * y, y], -1),
        jnp.stack([-x, -y, z], -1),
    ], -2)


def window_rotation(R, t, A=None):
    """R (...,3,3) as seen in the window: Rz(phi) R_ray(t)^T R, phi the in-plane rotation of
    the image -> window affine A (...,3,3) (None: no rotation)."""
    Q = jnp.swapaxes(ray_rotation(t), -1, -2)
    if A is not None:
        phi = jnp.arctan2(A[..., 1, 0], A[..., 0, 0])
        c, s, o, z = jnp.cos(phi), jnp.sin(phi), jnp.ones_like(phi), jnp.zeros_like(phi)
        Rz = jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1),
                        jnp.stack([z, z, o], -1)], -2)
        Q = matmul(Rz, Q)
    return matmul(Q, R)


def canonical_pose(R, t, sym_R, sym_t, A=None):
    """The canonical symmetric equivalent of poses R (...,3,3), t (...,3) (module
    docstring): (R S_k, R o_k + t) with k maximising trace(window_rotation(R, t, A) S_k).
    sym_R (M,3,3), sym_t (M,3): symmetry_transforms (M = 1, the identity: the pose itself).
    -> (R', t', k (...,) int)."""
    sym_R = jnp.asarray(sym_R, R.dtype)
    sym_t = jnp.asarray(sym_t, t.dtype)
    W = window_rotation(R, t, A)
    # trace(W S_k) = sum_ij W_ij S_k,ji
    k = jnp.argmax(jnp.einsum("...ij,mji->...m", W, sym_R), axis=-1)
    S, o = sym_R[k], sym_t[k]
    return matmul(R, S), jnp.einsum("...ij,...j->...i", R, o) + t, k
