"""rmm_torch: robust multilinear (identity x expression) 3D face models from imperfect databases."""
from .database import LANDMARK_NAMES, FaceDatabase, Scan
from .errors import DataError
from .io import load_database
from .model import MultilinearModel
from .config import RMMConfig
from .logger import RunLogger, TensorBoardLogger
from .trainer import RMMResult, RMMTrainer

__all__ = ["FaceDatabase", "Scan", "DataError", "load_database", "MultilinearModel", "LANDMARK_NAMES", "RMMConfig", "RMMResult",
           "RMMTrainer", "RunLogger", "TensorBoardLogger"]
__version__ = "0.1.0"
