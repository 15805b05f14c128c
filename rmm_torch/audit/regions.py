"""Face regions of a template: each vertex belongs to the nearest of a few region centres placed
from the template's canonical landmarks (eyes, nose, mouth, chin, and forehead and cheeks placed
from them), so that an error can be told by where on the face it is."""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import torch

from ..errors import DataError
from ..landmarks import LandmarkSet

#: the regions, in order; left and right follow the template (left: smaller x)
REGION_NAMES = ("forehead", "left eye", "right eye", "nose", "left cheek", "right cheek", "mouth", "chin")
#: without canonical landmarks the template is split into this many patches (farthest-point centres)
FALLBACK_PATCHES = 8


@dataclass
class FaceRegions:
    """A partition of the template's n vertices: ``labels`` long [n] (index into ``names``)."""

    names: List[str]
    labels: torch.Tensor

    def masks(self) -> torch.Tensor:
        """bool [R, n]: the vertices of each region."""
        return self.labels[None, :] == torch.arange(len(self.names))[:, None]


def _centres(points: np.ndarray) -> np.ndarray:
    """[8, 3] the region centres from the 13 canonical landmarks ``points`` [13, 3] (LANDMARK_NAMES' order)."""
    left_eye, right_eye = points[[0, 1]].mean(0), points[[2, 3]].mean(0)
    eyes = 0.5 * (left_eye + right_eye)
    mouth = points[[8, 9, 10, 11]].mean(0)
    up = eyes - mouth  # from the mouth to the eyes: about 1/3 of the face's height
    across = right_eye - left_eye
    forehead = eyes + 0.8 * up
    cheek = 0.5 * (eyes + mouth)  # halfway between the eyes and the mouth, then out to each side
    left_cheek = cheek - 0.6 * across + 0.1 * up
    right_cheek = cheek + 0.6 * across + 0.1 * up
    return np.stack([forehead, left_eye, right_eye, points[4], left_cheek, right_cheek, mouth, points[12]])


def face_regions(template: torch.Tensor, landmarks: Optional[LandmarkSet]) -> FaceRegions:
    """The regions of ``template`` [n, 3] (e.g. the mean registered shape): :data:`REGION_NAMES` from
    ``landmarks``' canonical 13 points, else :data:`FALLBACK_PATCHES` patches around farthest-point
    centres ("patch 1" ...)."""
    v = template.detach().to("cpu", torch.float64).numpy()
    centres, names = None, None
    if landmarks is not None:
        try:
            canonical = landmarks.convention("canonical")
        except DataError:
            canonical = None
        if canonical is not None:
            centres, names = _centres(canonical.positions(torch.from_numpy(v)).numpy()), list(REGION_NAMES)
    if centres is None:
        k = min(FALLBACK_PATCHES, len(v))
        chosen = [int(np.argmin(((v - v.mean(0)) ** 2).sum(1)))]
        distance = ((v - v[chosen[0]]) ** 2).sum(1)
        for _ in range(k - 1):
            chosen.append(int(np.argmax(distance)))
            distance = np.minimum(distance, ((v - v[chosen[-1]]) ** 2).sum(1))
        centres, names = v[chosen], [f"patch {j + 1}" for j in range(k)]
    labels = np.argmin(((v[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)
    return FaceRegions(names, torch.from_numpy(labels).long())
