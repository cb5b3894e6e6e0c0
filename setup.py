from glob import glob

from setuptools import find_packages, setup

package_name = "jointfusion_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/config/labels", glob("config/labels/*.yaml")),
        ("share/" + package_name + "/config/labels/remap", glob("config/labels/remap/*.yaml")),
    ],
    package_data={package_name: ["models/weights/*.safetensors"]},
    include_package_data=False,
    install_requires=["setuptools"],
    extras_require={"test": ["pytest"]},
    zip_safe=False,
    maintainer="jointfusion_ros developers",
    maintainer_email="jointfusion@example.invalid",
    description="Online joint 3D reconstruction and semantic mapping (learned TSDF fusion) for ROS 2.",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "mapper = jointfusion_ros.ros.node:main",
            "jointfusion = jointfusion_ros.cli:main",
        ],
    },
)
