"""Geometry: (w, x, y, z) Hamilton quaternions, rotation matrices, rigid alignment, validators.

SciPy's scalar-last quaternions are converted only inside this package.
"""

from handctl.geometry.alignment import RigidAlignment, kabsch, rotation_from_centered
from handctl.geometry.checks import (
    check_finite,
    check_points,
    check_quaternion,
    check_rotation_matrix,
    check_shape,
)
from handctl.geometry.quaternions import (
    angular_velocity_from_quaternions,
    matrix_from_quaternion,
    quaternion_angle,
    quaternion_canonical,
    quaternion_conjugate,
    quaternion_from_axis_angle,
    quaternion_from_matrix,
    quaternion_from_rotvec,
    quaternion_from_scipy,
    quaternion_multiply,
    quaternion_normalize,
    quaternion_rotate,
    quaternion_slerp,
    rotvec_from_quaternion,
    scipy_from_quaternion,
)
from handctl.geometry.rotations import (
    rotation_angle,
    rotation_from_rotvec,
    rotation_x,
    rotation_y,
    rotation_z,
    rotvec_from_rotation,
    skew,
    wrap_angle,
)

__all__ = [
    "RigidAlignment",
    "angular_velocity_from_quaternions",
    "check_finite",
    "check_points",
    "check_quaternion",
    "check_rotation_matrix",
    "check_shape",
    "kabsch",
    "matrix_from_quaternion",
    "quaternion_angle",
    "quaternion_canonical",
    "quaternion_conjugate",
    "quaternion_from_axis_angle",
    "quaternion_from_matrix",
    "quaternion_from_rotvec",
    "quaternion_from_scipy",
    "quaternion_multiply",
    "quaternion_normalize",
    "quaternion_rotate",
    "quaternion_slerp",
    "rotation_angle",
    "rotation_from_centered",
    "rotation_from_rotvec",
    "rotation_x",
    "rotation_y",
    "rotation_z",
    "rotvec_from_quaternion",
    "rotvec_from_rotation",
    "scipy_from_quaternion",
    "skew",
    "wrap_angle",
]
