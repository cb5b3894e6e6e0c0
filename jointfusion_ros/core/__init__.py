"""ROS-free mapping core: frames, the sparse block map, extraction, integration, meshing.

This package imports only torch, numpy, scikit-image, the kernel library (NVIDIA Warp) and the
standard library (a test enforces it).
"""

from jointfusion_ros.core.config import IntegratorConfig, MapConfig, MapperConfig, MeshConfig
from jointfusion_ros.core.frame import Frame, IntegrationResult, StageTimings
from jointfusion_ros.core.labels import LabelMap
from jointfusion_ros.core.mapper import Mapper
from jointfusion_ros.core.meshing import Mesh

__all__ = [
    "Frame",
    "IntegrationResult",
    "IntegratorConfig",
    "LabelMap",
    "MapConfig",
    "Mapper",
    "MapperConfig",
    "Mesh",
    "MeshConfig",
    "StageTimings",
]
