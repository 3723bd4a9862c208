"""pcal: voxel-centric active learning for LiDAR semantic segmentation."""

__version__ = "0.1.0"
