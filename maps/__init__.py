"""imloc.maps: the map container, its codecs, presets, byte budgets and dataset readers (torch-free)."""

from .errors import DatasetError, ImlocError, InputError, MapFormatError, ModelError
from .geometry import Camera, camera_center, pose_errors, qvec_to_rotmat, rotmat_to_qvec

__all__ = [
    "Camera",
    "DatasetError",
    "ImlocError",
    "InputError",
    "MapFormatError",
    "ModelError",
    "camera_center",
    "pose_errors",
    "qvec_to_rotmat",
    "rotmat_to_qvec",
]
