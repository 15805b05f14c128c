"""rmm_torch: robust multilinear (identity x expression) 3D face models from imperfect databases."""
from .database import LANDMARK_NAMES, FaceDatabase, Scan
from .errors import DataError
from .model import MultilinearModel
from .trainer import RMMConfig, RMMResult, RMMTrainer

__all__ = ["FaceDatabase", "Scan", "DataError", "MultilinearModel", "LANDMARK_NAMES", "RMMConfig", "RMMResult",
           "RMMTrainer"]
__version__ = "0.1.0"
