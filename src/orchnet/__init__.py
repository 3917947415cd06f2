"""orchnet: 3D-LiDAR place recognition and loop-closure detection in orchards."""

__version__ = "0.1.0"
