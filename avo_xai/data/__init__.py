"""Data: KITTI odometry layout, the built-in synthetic world, segmentation masks, pose files."""
