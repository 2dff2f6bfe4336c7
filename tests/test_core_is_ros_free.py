"""opennerf_core imports no ROS package: every module imports in a fresh interpreter where ROS imports fail."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BLOCKED = ("rclpy", "sensor_msgs", "std_msgs", "geometry_msgs", "nav_msgs", "tf2_ros", "opennerf_interfaces")

# Runs in the child: a meta-path finder in front of all others refuses the ROS packages, then every module of the
# package argv[2] is imported. Prints one JSON object: {"modules": [...], "errors": {name: error}, "blocked_ok": bool}.
CHILD = textwrap.dedent(
    """
    import importlib, json, pkgutil, sys, traceback

    BLOCKED = set(sys.argv[1].split(","))

    class BlockRos:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"blocked ROS import: {name} (opennerf_core must not import ROS packages)")
            return None

    sys.meta_path.insert(0, BlockRos())
    for name in list(sys.modules):  # nothing ROS may be pre-imported (e.g. by a .pth file)
        if name.split(".")[0] in BLOCKED:
            del sys.modules[name]
    try:
        import rclpy  # noqa: F401
        blocked_ok = False
    except ImportError:
        blocked_ok = True

    errors = {}
    def record(name, exc=None):
        exc = exc or sys.exc_info()[1]
        errors[name] = "".join(traceback.format_exception_only(type(exc), exc)).strip()

    root = importlib.import_module(sys.argv[2])
    modules = [root.__name__]
    for info in pkgutil.walk_packages(root.__path__, root.__name__ + ".", onerror=record):
        modules.append(info.name)
        try:
            importlib.import_module(info.name)
        except BaseException as exc:  # SystemExit from a module is a failure too
            record(info.name, exc)
    print(json.dumps({"modules": modules, "errors": errors, "blocked_ok": blocked_ok}))
    """
)


def import_all_without_ros(package: str, extra_path: Path | None = None) -> dict:
    """Import every module of `package` in a child interpreter with ROS imports blocked; the child's report."""
    paths = [str(p) for p in (extra_path, REPO) if p is not None] + [os.environ.get("PYTHONPATH", "")]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths))
    result = subprocess.run(
        [sys.executable, "-c", CHILD, ",".join(BLOCKED), package],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, f"child failed:\n{result.stderr[-3000:]}"
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["blocked_ok"], "the import blocker did not stop `import rclpy`"
    return report


def test_blocker_reports_a_module_that_imports_ros(tmp_path):
    # The check itself: a package with one clean module and one that imports a ROS message package.
    pkg = tmp_path / "fake_core"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "clean.py").write_text("import json\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "leaky.py").write_text("from sensor_msgs.msg import Image\n")
    report = import_all_without_ros("fake_core", extra_path=tmp_path)
    assert sorted(report["modules"]) == ["fake_core", "fake_core.clean", "fake_core.sub", "fake_core.sub.leaky"]
    assert list(report["errors"]) == ["fake_core.sub.leaky"]
    assert "blocked ROS import: sensor_msgs" in report["errors"]["fake_core.sub.leaky"]


def test_every_core_module_imports_without_ros():
    report = import_all_without_ros("opennerf_core")
    assert "opennerf_core.types" in report["modules"]
    assert not report["errors"], "opennerf_core modules that fail without ROS:\n" + "\n".join(
        f"  {name}: {error}" for name, error in sorted(report["errors"].items())
    )
