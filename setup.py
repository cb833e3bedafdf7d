from glob import glob

from setuptools import setup

package_name = "sc3k_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=["sc3k_ros", "sc3k_core", "msg_tools"],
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
    entry_points={
        "console_scripts": [
            "keypoint_node = sc3k_ros.keypoint_node:main",
            "train = sc3k_core.cli:train_main",
            "eval = sc3k_core.cli:eval_main",
            "bench = sc3k_ros.bench:main",
            "demo = sc3k_ros.demo:main",
            "sc3k-train = sc3k_core.cli:train_main",
            "sc3k-eval = sc3k_core.cli:eval_main",
            "sc3k-bench = sc3k_ros.bench:main",
            "sc3k-demo = sc3k_ros.demo:main",
        ],
    },
)
