"""Post-impact dynamics: a small articulated-body integrator with ground and ball contact and PD
servos (:mod:`.physics`), the model it steps (:mod:`.model`), MuJoCo export (:mod:`.mjcf`) and the
hand-over from the kinematic response to physics and back to the clip (:mod:`.transition`)."""

from .mjcf import from_mujoco_state, mujoco_indices, to_mjcf, to_mujoco_state
from .model import Model, collision_shapes, make_model
from .transition import SimulatedResponse, pose_to_q, pose_velocity, simulate
from .physics import (DEFAULT_DT_S, Ball, Forces, SimParams, SimState, bias_forces, energy, initial_state,
                      integrate_positions, joint_frames, local_pose, mass_matrix, momentum, no_ball, rollout, step)

__all__ = ["Model", "make_model", "collision_shapes", "to_mjcf", "mujoco_indices", "to_mujoco_state",
           "from_mujoco_state", "SimParams", "SimState", "Ball", "Forces", "step", "rollout", "initial_state",
           "mass_matrix", "bias_forces", "energy", "momentum", "joint_frames", "local_pose", "integrate_positions",
           "no_ball", "DEFAULT_DT_S", "simulate", "SimulatedResponse", "pose_to_q", "pose_velocity"]
