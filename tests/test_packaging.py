"""The ament_python package ros2_opennerf: setup.py ships every package of the tree, its data files and
working console scripts, and a pip-built wheel holds what colcon would install."""

from __future__ import annotations

import configparser
import importlib
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import setuptools  # noqa: F401  (first: makes `distutils` setuptools' own copy, the one setup() reports to)

REPO = Path(__file__).resolve().parents[1]
TOP_LEVEL = ("opennerf_core", "msg_adapters", "ros2_opennerf")
CONSOLE_SCRIPTS = {"opennerf": "ros2_opennerf.cli:main", "opennerf_node": "ros2_opennerf.node:main"}


@pytest.fixture(scope="module")
def dist():
    """setup.py's Distribution, read without building anything."""
    from distutils.core import run_setup

    return run_setup(str(REPO / "setup.py"), stop_after="init")


def packages_in_tree() -> set[str]:
    """Dotted names of the directories under the top-level packages that hold python files."""
    found = set()
    for top in TOP_LEVEL:
        for path in [REPO / top, *sorted((REPO / top).rglob("*"))]:
            if path.is_dir() and "__pycache__" not in path.parts and any(path.glob("*.py")):
                found.add(".".join(path.relative_to(REPO).parts))
    return found


def test_setup_lists_every_package_in_the_tree(dist):
    in_tree = packages_in_tree()
    # A directory of modules without __init__.py would silently drop out of the installed package.
    missing_init = sorted(p for p in in_tree if not (REPO / p.replace(".", "/") / "__init__.py").is_file())
    assert not missing_init, f"directories with python files but no __init__.py: {missing_init}"
    assert set(dist.packages) == in_tree
    assert "opennerf_interfaces" not in dist.packages  # the ament_cmake package is built separately


def test_setup_data_files(dist):
    data_files = dict(dist.data_files)
    assert data_files["share/ament_index/resource_index/packages"] == ["resource/ros2_opennerf"]
    assert data_files["share/ros2_opennerf"] == ["package.xml"]
    launch = sorted(f"launch/{p.name}" for p in (REPO / "launch").glob("*.py"))
    config = sorted(f"config/{p.name}" for p in (REPO / "config").glob("*.yaml"))
    assert data_files["share/ros2_opennerf/launch"] == launch
    assert data_files["share/ros2_opennerf/config"] == config
    for files in data_files.values():
        for name in files:
            assert (REPO / name).is_file(), f"data file {name} listed in setup.py does not exist"


def test_setup_cfg_puts_scripts_where_ros2_run_looks():
    cfg = configparser.ConfigParser()
    cfg.read(REPO / "setup.cfg")
    assert cfg["develop"]["script_dir"] == "$base/lib/ros2_opennerf"
    assert cfg["install"]["install_scripts"] == "$base/lib/ros2_opennerf"


def test_version_matches_package_xml(dist):
    from catkin_pkg.package import parse_package

    assert dist.get_name() == parse_package(str(REPO / "package.xml")).name
    assert dist.get_version() == parse_package(str(REPO / "package.xml")).version


def test_console_scripts_import(dist):
    scripts = dict(line.replace(" ", "").split("=", 1) for line in dist.entry_points["console_scripts"])
    assert scripts == {name: target.replace(" ", "") for name, target in CONSOLE_SCRIPTS.items()}
    for name, target in scripts.items():
        module_name, attr = target.split(":")
        module = importlib.import_module(module_name)
        assert callable(getattr(module, attr, None)), f"console script {name}: {target} is not a callable"


def test_installed_console_scripts_exist():
    # setup_env.sh installs the package (editable) into the venv that runs the tests.
    from importlib.metadata import PackageNotFoundError, distribution

    try:
        installed = distribution("ros2_opennerf")
    except PackageNotFoundError:
        pytest.skip("ros2_opennerf is not installed in this environment (run scripts/setup_env.sh)")
    scripts = {ep.name: ep.value for ep in installed.entry_points if ep.group == "console_scripts"}
    assert scripts == CONSOLE_SCRIPTS
    bin_dir = Path(sys.executable).parent
    for name in CONSOLE_SCRIPTS:
        assert (bin_dir / name).is_file(), f"{bin_dir / name} missing"


def test_pip_wheel_holds_packages_and_data(dist, tmp_path):
    # Build from a copy so that the build/ and *.egg-info that setuptools writes stay out of the work tree.
    src = tmp_path / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("setup.py", "setup.cfg", "package.xml"):
        shutil.copy2(REPO / name, src / name)
    for name in ("resource", "launch", "config", *TOP_LEVEL):
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name, ignore=ignore)
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(tmp_path), "."]
    result = subprocess.run(cmd, cwd=src, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"pip wheel failed:\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
    (wheel,) = tmp_path.glob("ros2_opennerf-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())

    for package in dist.packages:
        for module in (REPO / package.replace(".", "/")).glob("*.py"):
            assert f"{package.replace('.', '/')}/{module.name}" in names
    data = "ros2_opennerf-0.1.0.data/data/share"
    assert f"{data}/ament_index/resource_index/packages/ros2_opennerf" in names
    assert f"{data}/ros2_opennerf/package.xml" in names
    for pattern, folder in (("launch/*.py", "launch"), ("config/*.yaml", "config")):
        for path in REPO.glob(pattern):
            assert f"{data}/ros2_opennerf/{folder}/{path.name}" in names
    entry_points = zipfile.ZipFile(wheel).read("ros2_opennerf-0.1.0.dist-info/entry_points.txt").decode()
    for name, target in CONSOLE_SCRIPTS.items():
        assert f"{name} = {target}" in entry_points
