"""The built-in synthetic driving world: city streets, ego car, independent traffic, ground truth.

It renders a camera on a car driving an irregular grid of city streets (lane markings,
sidewalks, textured facades, poles, trees, parked cars) with KITTI-like motion (stops, turns,
up to ~1.5 m a frame, small pitch and roll), moving cars, buses, trucks and pedestrians whose
motion is independent of the camera, illumination drift and occasional over-exposed frames. It
writes KITTI odometry layout plus per-pixel Cityscapes label ids and a moving-object mask,
the ground truth that KITTI cannot give. Deterministic: the same spec gives identical files.
"""

from avo_xai.data.synthetic.sequence import SequenceSpec, SyntheticSequence
from avo_xai.data.synthetic.writer import SequenceSummary, read_summary, write_sequence

__all__ = ["SequenceSpec", "SequenceSummary", "SyntheticSequence", "read_summary", "write_sequence"]
