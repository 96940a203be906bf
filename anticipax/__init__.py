"""anticipax: motion-captured characters that anticipate impacts, in JAX.

Conventions: Y up, metres, seconds, radians; quaternions wxyz. See DESIGN in the README.
"""

from ._xla import apply_defaults as _apply_xla_defaults

_apply_xla_defaults()

from . import quaternion  # noqa: E402
from .balance import (BalanceResult, BalancedAnticipation, Support, balance, balance_anticipation, balanced_poses,
                      desired_com, plant_feet)
from .body import Body
from .character import Character, JointLimits, make_character
from .data import default_clips, load_default
from .dataset import Dataset, generate, load_dataset, read_generate_config
from .io import (BVHError, DeepMimicError, load_bvh, load_deepmimic_character, load_deepmimic_motion,
                 load_humanoid_urdf, save_bvh)
from .kinematics import (SupportPolygon, com, com_ground, end_site_positions, fk, fk_transforms,
                         foot_contact_points, segment_coms, signed_distance_to_support, support_polygon)
from .motion import Motion, Pose, cycle, halt
from .metrics import Metrics
from .respond import Response, load_response, respond, response_window_s
from .timeline import Timeline
from .rig import Rig, RigError, detect_rig
from .rules import Anticipation, RuleParams, anticipate, anticipation_poses
from .sampler import Sampler
from .threat import Threat, ThreatFeatures, aim, aimed_threat, threat_features
from . import ik
from . import dynamics
from .dynamics import SimParams, SimulatedResponse, to_mjcf
from .skeleton import Skeleton, make_skeleton
from . import objectives
from .objectives import Objective
from .tune import TuneResult, tune
from .io.params import load_params, save_params

__version__ = "0.1.0"

__all__ = [
    "Body", "BVHError", "Character", "DeepMimicError", "JointLimits", "Motion", "Pose", "Rig", "RigError",
    "Skeleton", "SupportPolygon", "com", "com_ground", "default_clips", "detect_rig", "end_site_positions", "fk",
    "fk_transforms", "foot_contact_points", "load_bvh", "load_deepmimic_character", "load_deepmimic_motion",
    "load_default", "load_humanoid_urdf", "make_character", "make_skeleton", "quaternion", "save_bvh",
    "segment_coms", "signed_distance_to_support", "support_polygon", "Anticipation", "RuleParams", "Threat",
    "ThreatFeatures", "anticipate", "anticipation_poses", "threat_features", "ik", "BalanceResult",
    "BalancedAnticipation", "Support", "balance", "balance_anticipation", "balanced_poses", "desired_com", "plant_feet",
    "aimed_threat", "aim", "cycle", "Dataset", "generate", "load_dataset", "read_generate_config", "Sampler", "halt", "Metrics", "Response", "load_response", "respond", "response_window_s", "Timeline",
    "dynamics", "SimParams", "SimulatedResponse", "to_mjcf", "objectives", "Objective", "TuneResult", "tune",
    "load_params", "save_params",
]
