"""ament_python package ros2_opennerf: builds with colcon in a ROS 2 workspace and installs with pip."""

from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "ros2_opennerf"
HERE = Path(__file__).resolve().parent
# Top-level packages shipped here (each with its subpackages); opennerf_interfaces is a separate ament_cmake package.
TOP_LEVEL = ("opennerf_core", "msg_adapters", "ros2_opennerf")


def relative_glob(pattern: str) -> list[str]:
    """Files matching `pattern` under this directory, as the relative paths that data_files requires."""
    return sorted(str(Path(p).relative_to(HERE)) for p in glob(str(HERE / pattern)))


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(where=str(HERE), include=[f"{name}{suffix}" for name in TOP_LEVEL for suffix in ("", ".*")]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", relative_glob("launch/*.py")),
        (f"share/{PACKAGE}/config", relative_glob("config/*.yaml")),
    ],
    # Python dependencies come from requirements/*.txt (pip) or package.xml (rosdep), as in other ROS 2 packages.
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="ros2-opennerf maintainers",
    maintainer_email="maintainers@example.com",
    description="Open-NeRF for ROS 2: open-vocabulary 3D segmentation from posed images, queried in language.",
    license="Apache-2.0",
    python_requires=">=3.11",
    entry_points={
        "console_scripts": [
            "opennerf = ros2_opennerf.cli:main",
            "opennerf_node = ros2_opennerf.node:main",
        ],
    },
)
