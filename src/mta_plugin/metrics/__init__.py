"""Evaluation metrics: dense captioning m@IoU=k, captions from GT boxes, caption coherence and nuScenes detection.

Example:
    >>> from mta_plugin.metrics import CaptionCoherence, DenseCaptioning, GTBoxCaptioning, NuScenesDetection
    >>> det = NuScenesDetection()
    >>> cap = DenseCaptioning(scorers=("bleu", "cider", "rouge"))
    >>> from_gt = GTBoxCaptioning(scorers=("bleu", "cider", "rouge"))
    >>> coherence = CaptionCoherence(angle_tolerance=22.5, distance_abs_tol=2.0, distance_rel_tol=0.2)
"""

from mta_plugin.metrics import functional
from mta_plugin.metrics.coherence import CaptionCoherence
from mta_plugin.metrics.dense_captioning import DenseCaptioning
from mta_plugin.metrics.functional.coherence import COHERENCE_METRICS
from mta_plugin.metrics.functional.nuscenes_detection import DetectionConfig
from mta_plugin.metrics.gt_box_captioning import GT_BOX_METRICS, GTBoxCaptioning
from mta_plugin.metrics.nuscenes_detection import NuScenesDetection
from mta_plugin.metrics.readouts import DetectionCaptionAgreement, FactReadout

__all__ = ["COHERENCE_METRICS", "GT_BOX_METRICS", "CaptionCoherence", "DenseCaptioning", "DetectionCaptionAgreement",
           "DetectionConfig", "FactReadout", "GTBoxCaptioning", "NuScenesDetection", "functional"]
