"""Dependency direction (DESIGN.md §3): core imports no ROS and nothing else of the package;
only ros/ and the CLI import ros/; rclpy and ROS messages only inside ros/."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[2] / "jointfusion_ros"
ROS_MODULES = {"rclpy", "sensor_msgs", "geometry_msgs", "nav_msgs", "visualization_msgs", "std_msgs", "std_srvs",
               "diagnostic_msgs", "builtin_interfaces", "rcl_interfaces", "rosidl_runtime_py"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def _modules(sub: str = "") -> list[Path]:
    return sorted((PKG / sub).rglob("*.py"))


def test_core_imports_only_torch_numpy_skimage_warp_and_itself():
    allowed_third_party = {"torch", "numpy", "skimage", "warp"}  # warp: the kernel library (DESIGN.md §3)
    for path in _modules("core"):
        for name in _imports(path):
            top = name.split(".")[0]
            if top == "jointfusion_ros":
                assert name.startswith("jointfusion_ros.core"), f"{path.name} imports {name}"
            elif top not in allowed_third_party:
                import sys

                assert top in sys.stdlib_module_names or top == "__future__", f"{path.name} imports {name}"


def test_ros_is_imported_only_by_ros_and_the_cli():
    for path in _modules():
        rel = path.relative_to(PKG)
        in_ros = rel.parts[0] == "ros"
        for name in _imports(path):
            if name.split(".")[0] in ROS_MODULES:
                assert in_ros, f"{rel} imports {name}"
            if name.startswith("jointfusion_ros.ros"):
                assert in_ros or rel.name == "cli.py", f"{rel} imports {name}"


def test_the_checks_see_the_package():
    assert len(_modules("core")) >= 8 and (PKG / "ros" / "node.py").is_file()
