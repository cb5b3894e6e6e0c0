"""Locating the package's configuration files (label maps, mapper.yaml) in any install layout."""

from __future__ import annotations

import sys
from pathlib import Path

import yaml

from jointfusion_ros.core.labels import LabelMap

PACKAGE = "jointfusion_ros"


def config_dir() -> Path:
    """The `config/` directory: the source tree's, pip's `share/`, or the ament share directory."""
    here = Path(__file__).resolve().parent
    candidates = [here.parent / "config"]  # the source tree (also an editable install)
    if len(here.parents) > 3:  # PREFIX/lib/pythonX.Y/site-packages/jointfusion_ros (colcon, pip)
        candidates.append(here.parents[3] / "share" / PACKAGE / "config")
    candidates.append(Path(sys.prefix) / "share" / PACKAGE / "config")  # pip install . into this environment
    for c in candidates:
        if (c / "labels").is_dir():
            return c
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory(PACKAGE)) / "config"
        if (share / "labels").is_dir():
            return share
        candidates.append(share)
    except (ImportError, LookupError, OSError, ValueError):
        pass
    raise FileNotFoundError(
        "jointfusion_ros config directory not found (looked in: " + ", ".join(str(c) for c in candidates) + ")"
    )


def load_label_map(name_or_path: str = "scannet20") -> LabelMap:
    """Load a label map by name (from `config/labels/NAME.yaml`) or by path (.yaml or .json)."""
    path = Path(name_or_path)
    if not path.suffix:
        path = config_dir() / "labels" / f"{name_or_path}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"label map not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML/JSON ({exc.__class__.__name__})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a label map must be a mapping with a 'classes' list")
    return LabelMap.from_dict(data)
