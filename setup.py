"""ament_python package: ``colcon build`` with a full ROS install, or ``pip install -e .[ros]`` without."""

from glob import glob

from setuptools import find_packages, setup

package_name = "scim_ros"
NODES = ["player", "recorder", "segmentation", "mapping", "rendering", "discovery", "trainer"]

setup(
    name=package_name,
    version="0.2.0",
    packages=find_packages(include=["scim_ros", "scim_ros.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
        ("share/" + package_name + "/config",
         glob("scim_ros/config/*.yaml") + glob("scim_ros/config/*.xml") + glob("scim_ros/config/*.rviz")),
    ],
    package_data={"scim_ros": ["models/*.pt", "models/*.json", "config/*.yaml", "config/*.xml", "config/*.rviz"]},
    include_package_data=True,
    python_requires=">=3.10",
    install_requires=[
        "numpy", "scipy", "scikit-learn", "torch", "open3d", "hdbscan", "scikit-optimize",
        "rosbags", "pyyaml", "pillow", "matplotlib", "tqdm",
    ],
    extras_require={
        "ros": ["ros-jazzy-rclpy", "ros-jazzy-common-interfaces", "ros-jazzy-rmw-fastrtps-cpp"],
        "dev": ["pytest", "ruff", "mcap", "mcap-ros2-support"],
    },
    zip_safe=True,
    maintainer="scim_ros developers",
    maintainer_email="scim_ros@example.com",
    description="SCIM: simultaneous clustering, inference and mapping for open-world semantic scene understanding",
    license="BSD-3-Clause",
    entry_points={
        "console_scripts": ["scim = scim_ros.cli.main:main"]
        + [f"{n}_node = scim_ros.ros.nodes.{n}_node:main" for n in NODES],
    },
)
