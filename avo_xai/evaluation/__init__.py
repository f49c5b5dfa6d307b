"""Evaluation of estimated trajectories: alignment and odometry metrics."""

from avo_xai.evaluation.alignment import (
                                        ALIGN_MODES,
                                        SimilarityTransform,
                                        align_trajectory,
                                        umeyama,
)
from avo_xai.evaluation.metrics import (
                                        KITTI_LENGTHS,
                                        LengthBreakdown,
                                        OdometryMetrics,
                                        SegmentError,
                                        evaluate_odometry,
                                        evaluate_pose_files,
                                        segment_errors,
)

__all__ = [
    "ALIGN_MODES", "KITTI_LENGTHS", "LengthBreakdown", "OdometryMetrics", "SegmentError",
    "SimilarityTransform", "align_trajectory", "evaluate_odometry", "evaluate_pose_files",
    "segment_errors", "umeyama",
]
