"""jointfusion_ros: online joint 3D reconstruction and semantic mapping for ROS 2."""

__version__ = "0.1.0"
