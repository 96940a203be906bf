"""File formats at the edge: BVH, DeepMimic characters, clips and pybullet's URDF."""

from .bvh import BVHError, bvh_text, load_bvh, read_bvh_data, save_bvh
from .deepmimic import DeepMimicError, load_deepmimic_character, load_deepmimic_motion, load_humanoid_urdf

__all__ = ["BVHError", "bvh_text", "load_bvh", "read_bvh_data", "save_bvh", "DeepMimicError",
           "load_deepmimic_character", "load_deepmimic_motion", "load_humanoid_urdf"]
