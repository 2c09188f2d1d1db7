"""Pure-jnp geometry: camera, box corners, SO(3), weighted DLT and PnP. Any leading batch
shape; jit- and vmap-safe; dtype follows the inputs."""

from hmapjax.geometry.box import BOX_EDGES, CORNER_BITS, NUM_CORNERS, box_corners
from hmapjax.geometry.camera import crop_intrinsics, intrinsics, project, project_camera, transform
from hmapjax.geometry.dlt import (
    MIN_POINTS,
    normal_matrix,
    pose_from_projection,
    reproject,
    weighted_dlt,
    weighted_dlt_with_info,
)
from hmapjax.geometry.linalg import smallest_eigenvector
from hmapjax.geometry.pnp import distinct_points, refine_pose, solve_pnp, solve_pnp_with_info
from hmapjax.geometry.so3 import (
    exp_map,
    geodesic_angle,
    look_at,
    nearest_rotation,
    quaternion_to_matrix,
    random_rotation,
    sample_view_sphere,
    skew,
)

__all__ = [
    "BOX_EDGES", "CORNER_BITS", "NUM_CORNERS", "MIN_POINTS", "distinct_points", "box_corners",
    "crop_intrinsics", "intrinsics",
    "project", "project_camera", "transform", "normal_matrix", "pose_from_projection",
    "reproject",
    "weighted_dlt", "weighted_dlt_with_info", "smallest_eigenvector", "refine_pose",
    "solve_pnp", "solve_pnp_with_info", "exp_map", "geodesic_angle", "look_at",
    "nearest_rotation", "quaternion_to_matrix", "random_rotation", "sample_view_sphere", "skew",
]
