"""Rotations as unit quaternions (wxyz), the one rotation type inside anticipax: products,
rotation of vectors, the exponential and log maps, slerp, and Euler angles at the file edge. See
the glossary in :mod:`anticipax._src.quaternion`."""

from ._src.quaternion import (angle_between, conjugate, euler_to_quat_np, from_axis_angle, from_rotvec, identity,
                              multiply, normalize, quat_to_euler_np, quat_to_matrix_np, rotate, slerp, slerp_np,
                              to_matrix, to_rotvec, to_rotvec_near)

__all__ = ["identity", "multiply", "conjugate", "rotate", "normalize", "from_axis_angle", "from_rotvec", "to_rotvec",
           "to_rotvec_near", "to_matrix", "slerp", "angle_between", "euler_to_quat_np", "quat_to_euler_np",
           "quat_to_matrix_np", "slerp_np"]
