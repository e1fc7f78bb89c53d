"""Model outputs to detections: NMS and YOLOX-style scoring, in numpy (the runtime has no torch)."""

from edge_runtime.postprocess.detections import (
    EVAL_CONF_THRESHOLD,
    MAX_DETECTIONS,
    NMS_IOU_THRESHOLD,
    PREDICT_CONF_THRESHOLD,
    Detections,
    postprocess,
)
from edge_runtime.postprocess.nms import PostprocessError, nms

__all__ = [
    "Detections",
    "EVAL_CONF_THRESHOLD",
    "MAX_DETECTIONS",
    "NMS_IOU_THRESHOLD",
    "PREDICT_CONF_THRESHOLD",
    "PostprocessError",
    "nms",
    "postprocess",
]
