"""File formats at the edge: BVH, DeepMimic characters and clips, pybullet's URDF, anticipax's
numpy archives, rule-parameter files and configuration files."""

from .._src.io.archive import ArchiveError, load_tree, save_tree
from .._src.io.bvh import BVHError, ChannelLossWarning, bvh_text, load_bvh, read_bvh_data, save_bvh
from .._src.io.config import ConfigError, read_config
from .._src.io.deepmimic import DeepMimicError, load_deepmimic_character, load_deepmimic_motion, load_humanoid_urdf
from .._src.io.params import load_params, save_params

__all__ = ["BVHError", "ChannelLossWarning", "bvh_text", "load_bvh", "read_bvh_data", "save_bvh", "DeepMimicError",
           "load_deepmimic_character", "load_deepmimic_motion", "load_humanoid_urdf", "ArchiveError", "load_tree",
           "save_tree", "ConfigError", "read_config", "load_params", "save_params"]
