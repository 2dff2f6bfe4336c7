"""TUM trajectory files: one line per pose, ``stamp tx ty tz qx qy qz qw`` (the TUM RGB-D benchmark's format).

The pose is the camera (optical frame) in the fixed frame; stamps are seconds (any float; image folders use the
image's position in sorted order).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


def write_tum(path: str | Path, stamps: Sequence[float], poses_c2w: Sequence[np.ndarray] | np.ndarray) -> Path:
    """Write ``poses_c2w`` ([N, 4, 4] camera-to-world) with their ``stamps`` ([N] seconds) as a TUM file.

    Written to a temporary name and renamed, so a reader never sees half a file. Returns the path."""
    poses = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    if len(stamps) != len(poses):
        raise ValueError(f"write_tum: {len(stamps)} stamps for {len(poses)} poses; expected one stamp per pose")
    if not np.all(np.isfinite(poses)):
        raise ValueError("write_tum: poses must be finite [4, 4] transforms")
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # [N, 4] x y z w
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# timestamp tx ty tz qx qy qz qw (camera optical frame in the fixed frame)"]
    for stamp, T, q in zip(stamps, poses, quats, strict=True):
        values = [*T[:3, 3], *q]
        lines.append(f"{stamp:.9f} " + " ".join(f"{v:.9f}" for v in values))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (stamps [N] float64 seconds, poses_c2w [N, 4, 4]); ``#`` lines and blank lines skipped."""
    path = Path(path)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 8:
            raise ValueError(f"{path}:{number}: expected 8 numbers 'stamp tx ty tz qx qy qz qw', got {len(fields)}")
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            raise ValueError(f"{path}:{number}: not a number in {line!r}") from None
    data = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    if len(data):
        poses[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()
        poses[:, :3, 3] = data[:, 1:4]
    return data[:, 0].copy(), poses
