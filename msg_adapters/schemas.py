"""Full ``ros2msg`` schema texts for MCAP channels, as rosbag2 and mcap_ros2 write them.

A schema is the main ``.msg`` definition followed, depth first and each type once, by every type it uses::

    <definition of pkg/msg/Type>
    ================================================================================
    MSG: dep_pkg/Dep
    <definition of dep_pkg/Dep>
    ...

Definitions come from the ``.msg`` files installed under ``<prefix>/share/<pkg>/msg/`` (prefixes from
``AMENT_PREFIX_PATH`` and then ``sys.prefix``, i.e. the venv), or from the built-in texts below for packages that
are not installed here (``tf2_msgs``).
"""

from __future__ import annotations

import os
import re
import sys
from functools import lru_cache
from pathlib import Path

from msg_adapters.errors import UnknownMessageTypeError

SEPARATOR = "=" * 80
"""The line rosbag2 puts between definitions."""

BUILTIN_DEFINITIONS: dict[str, str] = {
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
}
"""``pkg/Name`` -> .msg text for types used by the project whose packages are not installed in the venv."""

PRIMITIVE_TYPES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 string wstring".split()
)
"""Field types that are not messages (no dependency)."""

_ARRAY_OR_BOUND = re.compile(r"(\[[^\]]*\]|<=\d+)")


def normalize_type_name(type_name: str) -> tuple[str, str]:
    """``"sensor_msgs/msg/Image"`` or ``"sensor_msgs/Image"`` -> ``("sensor_msgs", "Image")``."""
    parts = [p for p in type_name.strip().split("/") if p]
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f"message type {type_name!r}: expected 'pkg/msg/Name' or 'pkg/Name'")


def share_directories() -> list[Path]:
    """Install prefixes' ``share`` directories, in search order (AMENT_PREFIX_PATH first, then the venv)."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes += [sys.prefix]
    seen: list[Path] = []
    for prefix in prefixes:
        share = Path(prefix) / "share"
        if share.is_dir() and share not in seen:
            seen.append(share)
    return seen


@lru_cache(maxsize=256)
def msg_definition(type_name: str) -> str:
    """The .msg text of one type (installed file first, then the built-in text); raises UnknownMessageTypeError."""
    pkg, name = normalize_type_name(type_name)
    searched = []
    for share in share_directories():
        path = share / pkg / "msg" / f"{name}.msg"
        searched.append(str(share))
        if path.is_file():
            return path.read_text(encoding="utf-8")
    builtin = BUILTIN_DEFINITIONS.get(f"{pkg}/{name}")
    if builtin is not None:
        return builtin
    raise UnknownMessageTypeError(f"{pkg}/msg/{name}", searched)


def msg_dependencies(pkg: str, text: str) -> list[str]:
    """Message types (``pkg/Name``) used by the fields of a .msg text, in field order; constants are skipped."""
    deps: list[str] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 2 or "=" in tokens[1] or (len(tokens) > 2 and tokens[2].startswith("=")):
            continue  # a constant ("uint8 X=1", "uint8 X = 1"): primitive only, no dependency
        base = _ARRAY_OR_BOUND.sub("", tokens[0])
        if base in PRIMITIVE_TYPES:
            continue
        parts = base.split("/")
        if len(parts) == 1:
            # Same-package reference; "Header" alone is the legacy name of std_msgs/Header.
            dep = "std_msgs/Header" if base == "Header" and pkg != "std_msgs" else f"{pkg}/{base}"
        else:
            dep = f"{parts[0]}/{parts[-1]}"
        if dep not in deps:
            deps.append(dep)
    return deps


@lru_cache(maxsize=128)
def ros2msg_schema(type_name: str) -> str:
    """Full ros2msg schema text for an MCAP channel of ``type_name`` ("sensor_msgs/msg/Image" or "sensor_msgs/Image").

    Raises UnknownMessageTypeError when a type in the tree has no definition.
    """
    pkg, name = normalize_type_name(type_name)
    seen: set[str] = set()

    def with_dependencies(dep_pkg: str, dep_name: str) -> str:
        text = msg_definition(f"{dep_pkg}/{dep_name}")
        # Depth first, each dependency once, like rosbag2's LocalMessageDefinitionSource.
        for dep in msg_dependencies(dep_pkg, text):
            if dep in seen:
                continue
            seen.add(dep)
            sub_pkg, sub_name = dep.split("/")
            text += f"\n{SEPARATOR}\nMSG: {dep}\n" + with_dependencies(sub_pkg, sub_name)
        return text

    return with_dependencies(pkg, name)
