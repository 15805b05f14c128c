"""rmm_torch: robust multilinear (identity x expression) 3D face models from imperfect databases."""
from .database import FaceDatabase, Scan
from .landmarks import LANDMARK_NAMES, LandmarkSet
from .errors import DataError, FitError
from .io import load_database
from .model import MultilinearModel
from .config import RMMConfig
from .logger import RunLogger, TensorBoardLogger
from .trainer import RMMResult, RMMTrainer

__all__ = ["FaceDatabase", "Scan", "DataError", "FitError", "load_database", "MultilinearModel", "LANDMARK_NAMES",
           "LandmarkSet", "RMMConfig", "RMMResult",
           "RMMTrainer", "RunLogger", "TensorBoardLogger"]
__version__ = "0.1.0"
