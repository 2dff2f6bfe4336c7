"""Results a person looks at: relevancy heat maps and overlays (PNG), segmented clouds (PLY), written atomically."""

from __future__ import annotations

import contextlib
import glob
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

# Anchor colours of a perceptual "turbo"-like map, interpolated linearly.
_HEAT = np.array(
    [[48, 18, 59], [70, 107, 227], [40, 187, 236], [49, 241, 153], [163, 253, 61], [237, 208, 58], [251, 128, 34],
     [207, 43, 3], [122, 4, 3]], dtype=np.float64
)


def atomic_write_file(path: str | os.PathLike, write: Callable[[str], None]) -> None:
    """Run ``write(temporary_path)``, then make the result ``path`` atomically and durably.

    The temporary file lies in a directory beside ``path`` (same file system, hidden ``.NAME.PID.*.tmp/``); it is
    fsynced, renamed over ``path``, and the directory of ``path`` is fsynced so that the rename itself survives a
    power loss. A writer killed at any moment (kill -9 included) leaves ``path`` as it was: the old content or the
    new, never a partial file. A killed writer's temporary directory (named with its process id) is removed by the
    next write to ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_orphaned_temporaries(path)
    # A private directory beside ``path`` holds the temporary file: writers that make their own temporary files
    # beside their target (safetensors' ``.tmpXXXXXX``) leave them in it, and it goes as one when orphaned.
    tmpdir = tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    tmp = os.path.join(tmpdir, path.name)
    try:
        write(tmp)
        # the result gets the permissions open() gives (a writer may have made it 0600)
        os.chmod(tmp, _CREATE_MODE)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    _fsync_directory(path.parent)


def _umask() -> int:
    """The process umask, read without changing it (os.umask would, for every thread, for a moment)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022


_CREATE_MODE = 0o666 & ~_umask()


def _remove_orphaned_temporaries(path: Path) -> None:
    """Delete ``.NAME.PID.*.tmp`` beside ``path`` left by writers that no longer run (killed mid-write)."""
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        pid = tmp.name[len(path.name) + 2 :].split(".", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:  # its writer is gone: nobody will rename it
            if tmp.is_dir() and not tmp.is_symlink():
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    tmp.unlink()
        except OSError:  # alive under another user, or not ours to judge
            pass


def _fsync_directory(directory: Path) -> None:
    """Persist a directory's entries (a rename into it); a no-op where directories cannot be opened (Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically and durably (see :func:`atomic_write_file`)."""

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(data)

    atomic_write_file(path, write)


def _heat_table(levels: int = 256) -> np.ndarray:
    """[levels, 3] uint8: the anchor colours interpolated linearly."""
    x = np.linspace(0.0, len(_HEAT) - 1, levels)
    i0 = np.floor(x).astype(int).clip(0, len(_HEAT) - 2)
    frac = (x - i0)[:, None]
    return (_HEAT[i0] * (1 - frac) + _HEAT[i0 + 1] * frac).astype(np.uint8)


_HEAT_TABLE = _heat_table()


def heatmap(values: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """[H, W] float -> [H, W, 3] uint8 heat map (NaN -> black), through a 256-level table (a query draws one per
    answer, so it costs one lookup per pixel)."""
    v = np.asarray(values, dtype=np.float32)
    finite = np.isfinite(v)
    any_finite = bool(finite.any())
    lo = float(np.min(v[finite])) if vmin is None and any_finite else (vmin or 0.0)
    hi = float(np.max(v[finite])) if vmax is None and any_finite else (vmax if vmax is not None else 1.0)
    scale = (len(_HEAT_TABLE) - 1) / max(hi - lo, 1e-12)
    x = np.nan_to_num((v - np.float32(lo)) * np.float32(scale), nan=0.0, posinf=0.0, neginf=0.0)
    rgb = _HEAT_TABLE[np.rint(x.clip(0, len(_HEAT_TABLE) - 1)).astype(np.intp)]
    rgb[~finite] = 0
    return rgb


def overlay(rgb: np.ndarray, values: np.ndarray, threshold: float | None = None, alpha: float = 0.6) -> np.ndarray:
    """Blend a heat map over the image where relevancy exceeds ``threshold`` (all pixels when None)."""
    heat = heatmap(values)
    base = np.asarray(rgb)
    if base.shape[:2] != heat.shape[:2]:
        raise ValueError(f"overlay: image {base.shape[:2]} and relevancy {heat.shape[:2]} differ in size")
    mask = np.ones(values.shape, bool) if threshold is None else (np.nan_to_num(values, nan=-np.inf) >= threshold)
    out = np.array(base, dtype=np.uint8, copy=True)
    blend = (1 - alpha) * base[mask].astype(np.float32) + alpha * heat[mask].astype(np.float32)
    out[mask] = blend.clip(0, 255).astype(np.uint8)
    return out


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())


def write_ply(path: str | os.PathLike, xyz: np.ndarray, rgb: np.ndarray, relevancy: np.ndarray) -> None:
    """Binary little-endian PLY with x, y, z (float32), red, green, blue (uint8) and relevancy (float32)."""
    n = int(xyz.shape[0])
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                      ("relevancy", "<f4")])
    data = np.empty(n, dtype=dtype)
    data["x"], data["y"], data["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rgb = np.asarray(rgb).reshape(n, 3)
    data["red"], data["green"], data["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    data["relevancy"] = np.asarray(relevancy, dtype=np.float32).reshape(n)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment ros2-opennerf segmented cloud\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty float relevancy\nend_header\n"
    )
    atomic_write_bytes(path, header.encode("ascii") + data.tobytes())


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read back what :func:`write_ply` writes."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    n = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                      ("relevancy", "<f4")])
    data = np.frombuffer(raw[end:], dtype=dtype, count=n)
    return {
        "xyz": np.stack([data["x"], data["y"], data["z"]], axis=-1),
        "rgb": np.stack([data["red"], data["green"], data["blue"]], axis=-1),
        "relevancy": data["relevancy"].copy(),
    }


def _finite(obj: object) -> object:
    """NaN and infinities become null: strict JSON readers (jq, browsers) reject bare NaN."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def write_json(path: str | os.PathLike, obj: object) -> None:
    """Strict JSON (NaN -> null), written atomically."""
    text = json.dumps(_finite(obj), indent=2, sort_keys=False, allow_nan=False)
    atomic_write_bytes(path, (text + "\n").encode())


def safe_name(text: str) -> str:
    """A file-name-safe slug of a query."""
    slug = "".join(c if c.isalnum() else "_" for c in text.strip().lower()).strip("_")
    return slug[:60] or "query"
