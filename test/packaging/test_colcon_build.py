"""A ROS 2 user's build: `colcon build` in a fresh workspace installs a runnable package."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

from jointfusion_ros.ros.params import PARAMS

ROOT = Path(__file__).resolve().parents[2]


def _sources() -> list[str]:
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True, text=True)
    files = out.stdout.split() if out.returncode == 0 else []
    return [f for f in files if (ROOT / f).is_file()] or [
        str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file() and ".venv" not in p.parts and ".git" not in p.parts
    ]


def test_colcon_build_installs_the_executables_config_and_marker(tmp_path):
    src = tmp_path / "ws" / "src" / "jointfusion_ros"
    for rel in _sources():
        if rel.startswith(("test/", ".ci/")):
            continue
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, src / rel)
    colcon = Path(sys.executable).parent / "colcon"
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    r = subprocess.run([str(colcon), "build", "--event-handlers", "console_direct-"], cwd=tmp_path / "ws", env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    install = tmp_path / "ws" / "install" / "jointfusion_ros"
    mapper = install / "lib" / "jointfusion_ros" / "mapper"
    assert mapper.is_file() and os.access(mapper, os.X_OK)
    assert (install / "lib" / "jointfusion_ros" / "jointfusion").is_file()
    share = install / "share" / "jointfusion_ros"
    assert (share / "package.xml").is_file()
    assert (install / "share" / "ament_index" / "resource_index" / "packages" / "jointfusion_ros").is_file()
    installed = yaml.safe_load((share / "config" / "mapper.yaml").read_text())
    assert installed["mapper"]["ros__parameters"]["voxel_size_m"] == 0.01
    assert (share / "config" / "labels" / "scannet20.yaml").is_file()
    site = next((install / "lib").glob("python3*/site-packages"))
    run_env = dict(env, PYTHONPATH=str(site), AMENT_PREFIX_PATH=f"{install}{os.pathsep}{sys.prefix}")
    h = subprocess.run([str(mapper), "--help"], env=run_env, capture_output=True, text=True, timeout=120)
    assert h.returncode == 0 and "voxel_size_m" in h.stdout, h.stderr
    # the installed copy (not the source tree) finds its installed configuration
    probe = ("import jointfusion_ros, jointfusion_ros.resources as r; "
             "print(jointfusion_ros.__file__); print(r.config_dir()); print(r.load_label_map().names[1]); "
             "from jointfusion_ros.models.checkpoint import load_fusion_net, shipped_weights; "
             "load_fusion_net('v1'); print(shipped_weights('v1')); "
             "from jointfusion_ros.models.seg_checkpoint import load_seg_net, shipped_seg_weights; "
             "load_seg_net('light'); print(shipped_seg_weights('light'))")
    p = subprocess.run([sys.executable, "-c", probe], env=dict(run_env, AMENT_PREFIX_PATH=str(install)),
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = p.stdout.split()
    assert p.returncode == 0, p.stderr
    assert lines[0].startswith(str(site)) and lines[1].startswith(str(share)) and lines[2] == "wall"
    assert lines[3].startswith(str(site))  # the shipped fusion weights are installed with the package
    assert lines[4].startswith(str(site))  # and the segmentation weights


def test_mapper_yaml_mirrors_the_parameter_table():
    data = yaml.safe_load((ROOT / "config" / "mapper.yaml").read_text())
    assert data["mapper"]["ros__parameters"] == {p.name: p.default for p in PARAMS}
    text = (ROOT / "config" / "mapper.yaml").read_text()
    for p in PARAMS:  # every parameter is commented with its description
        assert p.description in text, p.name
