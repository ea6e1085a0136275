"""Evaluation metrics: dense captioning m@IoU=k and nuScenes detection, as torchmetrics.

Example:
    >>> from mta_plugin.metrics import DenseCaptioning, NuScenesDetection
    >>> det = NuScenesDetection()
    >>> cap = DenseCaptioning(scorers=("bleu", "cider", "rouge"))
"""

from mta_plugin.metrics import functional
from mta_plugin.metrics.dense_captioning import DenseCaptioning
from mta_plugin.metrics.functional.nuscenes_detection import DetectionConfig
from mta_plugin.metrics.nuscenes_detection import NuScenesDetection

__all__ = ["DenseCaptioning", "DetectionConfig", "NuScenesDetection", "functional"]
