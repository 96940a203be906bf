"""Post-impact dynamics: a small articulated-body integrator with ground and ball contact and PD
servos, the model it steps, MuJoCo (MJCF) export, and the hand-over from the kinematic response to
physics and back to the clip (after Zordan et al. 2005)."""

from .._src.dynamics.mjcf import from_mujoco_state, mujoco_indices, to_mjcf, to_mujoco_state
from .._src.dynamics.model import SHAPE_SOURCE_SKELETON, Model, collision_shapes, make_model
from .._src.dynamics.physics import (DEFAULT_DT_S, SOLVERS, Ball, Forces, SimParams, SimState, bias_forces, energy,
                                     initial_state, integrate_positions, joint_frames, local_pose, lowest_points,
                                     mass_matrix, momentum, no_ball, rollout, step, tree_solve)
from .._src.dynamics.library import Match, MotionLibrary
from .._src.dynamics.transition import SimulatedResponse, pose_to_q, pose_velocity, simulate

__all__ = ["Model", "make_model", "collision_shapes", "to_mjcf", "mujoco_indices", "to_mujoco_state",
           "from_mujoco_state", "SimParams", "SimState", "Ball", "Forces", "step", "rollout", "initial_state",
           "mass_matrix", "bias_forces", "energy", "momentum", "joint_frames", "local_pose", "integrate_positions",
           "lowest_points", "no_ball", "tree_solve", "DEFAULT_DT_S", "SOLVERS", "simulate", "SimulatedResponse",
           "pose_to_q", "pose_velocity", "SHAPE_SOURCE_SKELETON", "MotionLibrary", "Match"]
