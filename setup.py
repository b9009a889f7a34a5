"""Installs dynshield_ros as an ament_python package (colcon) or a plain pip package."""
import os
import runpy
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "dynshield_ros"

# Every executable of DESIGN §8; `ros2 run dynshield_ros <name>` finds them in lib/dynshield_ros.
_NODES = runpy.run_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), PACKAGE, "nodes", "__init__.py"))
EXECUTABLES = {**{name: _NODES["entry_point"](name) for name in _NODES["EXECUTABLES"]},
               "dynshield": "dynshield_ros.cli:main"}


def _tree(src: str) -> list:
    """(install dir, files) pairs that reproduce the folder `src` under share/<pkg>/."""
    out = []
    for root, _dirs, files in os.walk(src):
        paths = [os.path.join(root, f) for f in files if not f.startswith(".")]
        if paths:
            out.append((os.path.join("share", PACKAGE, root), paths))
    return out


if __name__ == "__main__":  # importable by the layout test without building
    setup(
        name=PACKAGE,
        version="0.1.0",
        packages=find_packages(exclude=["test"]),
        data_files=[
            ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
            ("share/" + PACKAGE, ["package.xml"]),
            *_tree("config"),
            *_tree("launch"),
            *_tree("policies"),
        ],
        install_requires=["setuptools"],
        zip_safe=True,
        maintainer="dynshield_ros maintainers",
        maintainer_email="maintainers@dynshield.invalid",
        description="Dynamic MPC safety shield for safe RL navigation (ROS 2 Jazzy).",
        license="Apache-2.0",
        entry_points={"console_scripts": [f"{k} = {v}" for k, v in EXECUTABLES.items()]},
    )
