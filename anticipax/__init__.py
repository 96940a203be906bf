"""anticipax: motion-captured characters that anticipate impacts, in JAX.

The public API is what this module lists (and the packages :mod:`anticipax.dynamics`,
:mod:`anticipax.io`, :mod:`anticipax.viz`, :mod:`anticipax.testing`, and the rotation helpers
:mod:`anticipax.quaternion`); the implementation lives in ``anticipax._src``, whose modules may
change without notice. Conventions: Y up, metres, seconds, radians; quaternions wxyz. The method,
the data flow and the conventions: ``docs/design.md``.
"""

from ._src.xla import apply_defaults as _apply_xla_defaults

_apply_xla_defaults()  # before anything starts JAX's backend

# characters and clips
from ._src.version import __version__  # noqa: E402
from ._src.skeleton import Skeleton, make_skeleton  # noqa: E402
from ._src.rig import Rig, RigError, RigWarning, detect_rig, rig_from_structure  # noqa: E402
from ._src.body import Body  # noqa: E402
from ._src.character import Character, make_character  # noqa: E402
from ._src.limits import JointLimits  # noqa: E402
from ._src.motion import Motion, Pose, cycle, fold_to_root, halt, placement_chain, sample  # noqa: E402
from ._src.data import default_clips, load_default  # noqa: E402
from ._src.io.bvh import BVHError, load_bvh, save_bvh  # noqa: E402
from ._src.io.deepmimic import (DeepMimicError, load_deepmimic_character, load_deepmimic_motion,  # noqa: E402
                                load_humanoid_urdf)
from ._src.kinematics import (SupportPolygon, com, com_ground, end_site_positions, fk, fk_transforms,  # noqa: E402
                              foot_contact_points, segment_coms, signed_distance_to_support, support_polygon)

# the threat and the anticipation
from ._src.params import RuleParams  # noqa: E402
from ._src.threat import (Threat, ThreatFeatures, aim, aimed_threat, body_frame, threat_features,  # noqa: E402
                          threat_position, threat_velocity)
from ._src.anticipation import (Anticipation, BalancedAnticipation, anticipate, anticipation_poses,  # noqa: E402
                                balance_anticipation, balanced_poses)
from ._src.balance import BalanceResult, balance  # noqa: E402
from ._src.support import Support, desired_com, plant_feet  # noqa: E402

# the response
from ._src.timeline import Timeline  # noqa: E402
from ._src.metrics import Metrics  # noqa: E402
from ._src.respond import Response, load_response, respond  # noqa: E402
from ._src.programs import keep_traced_programs  # noqa: E402
from ._src.timeline import response_window_s  # noqa: E402
from ._src.dynamics.transition import SimulatedResponse, simulate  # noqa: E402
from ._src.dynamics.library import MotionLibrary  # noqa: E402
from ._src.dynamics.physics import SimParams  # noqa: E402
from ._src.dynamics.mjcf import to_mjcf  # noqa: E402

# datasets and tuning
from ._src.sampler import Sampler  # noqa: E402
from ._src.dataset import Dataset, DatasetError, generate, load_dataset  # noqa: E402
from ._src.io.generate_config import read_generate_config  # noqa: E402
from ._src.io.tune_config import read_tune_config  # noqa: E402
from ._src.objectives import Objective  # noqa: E402
from ._src.tune import TuneResult, tune  # noqa: E402
from ._src.io.params import load_params, save_params  # noqa: E402
from ._src.io.archive import ArchiveError  # noqa: E402
from ._src.io.config import ConfigError  # noqa: E402

from . import dynamics, io, quaternion, viz  # noqa: E402

__all__ = [
    # characters and clips
    "Skeleton", "make_skeleton", "Rig", "RigError", "RigWarning", "detect_rig", "rig_from_structure", "Body", "Character", "JointLimits",
    "make_character", "Motion", "Pose", "cycle", "fold_to_root", "halt", "placement_chain", "sample", "default_clips", "load_default", "BVHError",
    "load_bvh", "save_bvh", "DeepMimicError", "load_deepmimic_character", "load_deepmimic_motion",
    "load_humanoid_urdf", "SupportPolygon", "com", "com_ground", "end_site_positions", "fk", "fk_transforms",
    "foot_contact_points", "segment_coms", "signed_distance_to_support", "support_polygon",
    # the threat and the anticipation
    "RuleParams", "Threat", "ThreatFeatures", "aim", "aimed_threat", "body_frame", "threat_features",
    "threat_position", "threat_velocity", "Anticipation", "anticipate", "anticipation_poses", "BalanceResult",
    "BalancedAnticipation", "Support", "balance", "balance_anticipation", "balanced_poses", "desired_com",
    "plant_feet",
    # the response
    "Timeline", "Metrics", "Response", "load_response", "respond", "keep_traced_programs", "response_window_s",
    "SimulatedResponse", "simulate", "MotionLibrary", "SimParams", "to_mjcf",
    # datasets and tuning
    "Sampler", "Dataset", "DatasetError", "generate", "load_dataset", "read_generate_config", "Objective",
    "TuneResult", "tune", "read_tune_config", "load_params", "save_params", "ArchiveError", "ConfigError",
    # packages
    "dynamics", "io", "quaternion", "viz", "__version__",
]
