from glob import glob
import sys

from setuptools import find_packages, setup


package_name = "sc3k_ros"

# One name per command in each place it is installed:
#   colcon (ament_python) runs `setup.py install` or `setup.py develop`, whose script
#   directory setup.cfg points at lib/sc3k_ros: the `ros2 run sc3k_ros <name>` names;
#   pip (`pip install -e .`, `make setup`) builds a wheel: the venv's bin/ gets sc3k-* names,
#   which cannot collide with other tools on PATH (a bare `eval` or `bench` would).
COMMANDS = {"train": "sc3k_core.training.cli:main", "eval": "sc3k_core.evaluation.cli:main",
            "bench": "sc3k_ros.tools.bench:main", "demo": "sc3k_ros.tools.demo:main"}
NODE = "keypoint_node = sc3k_ros.node.keypoint_node:main"


def console_scripts(argv: list) -> list:
    """The console scripts for this invocation of setup.py (see COMMANDS)."""
    if {"install", "develop"} & set(argv[1:]):
        return [NODE] + [f"{name} = {target}" for name, target in COMMANDS.items()]
    return [NODE] + [f"sc3k-{name} = {target}" for name, target in COMMANDS.items()]


setup(
    name=package_name,
    version="0.26.0",
    packages=find_packages(include=["sc3k_ros", "sc3k_ros.*", "sc3k_core", "sc3k_core.*",
                                    "msg_tools"]),
    package_data={"sc3k_core": ["models/*.safetensors", "models/*.md"],
                  "sc3k_ros": ["samples/*.pcd", "samples/*.md"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="sc3k_ros developers",
    maintainer_email="sc3k-ros@example.com",
    description="SC3K self-supervised 3D keypoints and poses for ROS 2",
    license="MIT",
    entry_points={"console_scripts": console_scripts(sys.argv)},
)
