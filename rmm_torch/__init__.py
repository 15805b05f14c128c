"""rmm_torch: robust multilinear (identity x expression) 3D face models from imperfect databases."""
from .database import LANDMARK_NAMES, FaceDatabase, Scan
from .errors import DataError
from .model import MultilinearModel

__all__ = ["FaceDatabase", "Scan", "DataError", "MultilinearModel", "LANDMARK_NAMES"]
__version__ = "0.1.0"
