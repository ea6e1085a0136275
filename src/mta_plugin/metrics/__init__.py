"""Evaluation metrics: dense captioning m@IoU=k, captions from GT boxes and nuScenes detection, as torchmetrics.

Example:
    >>> from mta_plugin.metrics import DenseCaptioning, GTBoxCaptioning, NuScenesDetection
    >>> det = NuScenesDetection()
    >>> cap = DenseCaptioning(scorers=("bleu", "cider", "rouge"))
    >>> from_gt = GTBoxCaptioning(scorers=("bleu", "cider", "rouge"))
"""

from mta_plugin.metrics import functional
from mta_plugin.metrics.dense_captioning import DenseCaptioning
from mta_plugin.metrics.functional.nuscenes_detection import DetectionConfig
from mta_plugin.metrics.gt_box_captioning import GT_BOX_METRICS, GTBoxCaptioning
from mta_plugin.metrics.nuscenes_detection import NuScenesDetection

__all__ = ["GT_BOX_METRICS", "DenseCaptioning", "DetectionConfig", "GTBoxCaptioning", "NuScenesDetection",
           "functional"]
