"""sensor_msgs/PointCloud2 <-> numpy (duck-typed; structured dtype built from the PointFields, as sensor_msgs_py).

Written clouds have fields x, y, z (float32), optionally rgb (float32 whose bits are a packed 0x00RRGGBB uint32,
as PCL and RViz expect) and relevancy (float32), little-endian, unorganised (height 1).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from msg_adapters.poses import fill_header, header_dict

POINTFIELD_DTYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
"""sensor_msgs/PointField datatype constant -> numpy dtype (without byte order)."""

FLOAT32 = 7


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """[N, 3] uint8 -> [N] float32 carrying the bits of 0x00RRGGBB."""
    rgb = np.asarray(rgb, dtype=np.uint32)
    packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
    return packed.astype(np.uint32).view(np.float32)


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """[N] float32 or uint32 holding 0x00RRGGBB bits -> [N, 3] uint8."""
    bits = np.ascontiguousarray(packed).view(np.uint32)
    return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=-1).astype(np.uint8)


def _check_inputs(
    xyz: np.ndarray, rgb: np.ndarray | None, relevancy: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    xyz = np.asarray(xyz, dtype=np.float32)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz: expected [N, 3], got shape {xyz.shape}")
    n = xyz.shape[0]
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3):
            raise ValueError(f"rgb: expected [{n}, 3] uint8 (one per point), got shape {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise ValueError(f"rgb: expected dtype uint8, got {rgb.dtype}")
    if relevancy is not None:
        relevancy = np.asarray(relevancy, dtype=np.float32).reshape(-1)
        if relevancy.shape != (n,):
            raise ValueError(f"relevancy: expected [{n}] (one per point), got shape {relevancy.shape}")
    return xyz, rgb, relevancy


def pointcloud2_from_arrays_dict(
    xyz: np.ndarray,
    rgb: np.ndarray | None = None,
    relevancy: np.ndarray | None = None,
    frame_id: str = "",
    stamp_ns: int = 0,
) -> dict:
    """xyz [N, 3], rgb [N, 3] uint8 | None, relevancy [N] | None -> sensor_msgs/PointCloud2 dict."""
    xyz, rgb, relevancy = _check_inputs(xyz, rgb, relevancy)
    names = ["x", "y", "z"] + (["rgb"] if rgb is not None else []) + (["relevancy"] if relevancy is not None else [])
    points = np.zeros(xyz.shape[0], dtype=np.dtype({"names": names, "formats": ["<f4"] * len(names)}))
    points["x"], points["y"], points["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if rgb is not None:
        points["rgb"] = pack_rgb(rgb)
    if relevancy is not None:
        points["relevancy"] = relevancy
    step = points.dtype.itemsize
    return {
        "header": header_dict(stamp_ns, frame_id),
        "height": 1,
        "width": int(xyz.shape[0]),
        "fields": [{"name": n, "offset": 4 * i, "datatype": FLOAT32, "count": 1} for i, n in enumerate(names)],
        "is_bigendian": False,
        "point_step": step,
        "row_step": step * int(xyz.shape[0]),
        "data": points.tobytes(),
        "is_dense": bool(np.all(np.isfinite(xyz))),
    }


def pointcloud2_from_arrays(
    xyz: np.ndarray,
    rgb: np.ndarray | None = None,
    relevancy: np.ndarray | None = None,
    frame_id: str = "",
    stamp_ns: int = 0,
) -> Any:
    """xyz [N, 3], rgb [N, 3] uint8 | None, relevancy [N] | None -> rclpy sensor_msgs/PointCloud2."""
    from sensor_msgs.msg import PointCloud2, PointField

    d = pointcloud2_from_arrays_dict(xyz, rgb, relevancy, frame_id, stamp_ns)
    msg = PointCloud2(
        height=1,
        width=d["width"],
        is_bigendian=False,
        point_step=d["point_step"],
        row_step=d["row_step"],
        is_dense=d["is_dense"],
    )
    fill_header(msg.header, stamp_ns, frame_id)
    msg.fields = [PointField(**f) for f in d["fields"]]
    msg.data = d["data"]
    return msg


def pointcloud2_dtype(msg: Any) -> np.dtype:
    """Structured dtype of one point (fields at their offsets, itemsize = point_step, message byte order)."""
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    point_step = int(msg.point_step)
    for f in msg.fields:
        if int(f.datatype) not in POINTFIELD_DTYPES:
            raise ValueError(f"PointCloud2 field {f.name!r}: unknown datatype {f.datatype} (expected 1..8)")
        base = np.dtype(order + POINTFIELD_DTYPES[int(f.datatype)])
        count = max(int(f.count), 1)
        fmt = base if count == 1 else np.dtype((base, (count,)))
        if int(f.offset) + fmt.itemsize > point_step:
            raise ValueError(
                f"PointCloud2 field {f.name!r}: offset {f.offset} + {fmt.itemsize} bytes"
                f" exceeds point_step {point_step}"
            )
        names.append(str(f.name))
        formats.append(fmt)
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def pointcloud2_to_structured(msg: Any) -> np.ndarray:
    """PointCloud2 -> [height * width] structured array (row_step padding removed; a view when unpadded)."""
    dtype = pointcloud2_dtype(msg)
    height, width, row_step = int(msg.height), int(msg.width), int(msg.row_step)
    if row_step < width * dtype.itemsize:
        raise ValueError(f"PointCloud2 row_step: {row_step} < width {width} x point_step {dtype.itemsize}")
    raw = np.frombuffer(msg.data, dtype=np.uint8) if not isinstance(msg.data, list) else np.asarray(msg.data, np.uint8)
    if raw.size < row_step * height:
        raise ValueError(f"PointCloud2 data: {raw.size} bytes, expected row_step {row_step} x height {height}")
    rows = raw[: row_step * height].reshape(height, row_step)[:, : width * dtype.itemsize]
    return np.ascontiguousarray(rows).view(dtype).reshape(-1)


def _field_as(points: np.ndarray, name: str, dtype: str) -> np.ndarray:
    return points[name].astype(np.dtype(dtype), copy=True)


def pointcloud2_to_arrays(msg: Any) -> dict[str, np.ndarray | None]:
    """PointCloud2 -> {"xyz": [N, 3] float32, "rgb": [N, 3] uint8 | None, "relevancy": [N] float32 | None}."""
    points = pointcloud2_to_structured(msg)
    names = points.dtype.names or ()
    missing = [n for n in ("x", "y", "z") if n not in names]
    if missing:
        raise ValueError(f"PointCloud2 fields: missing {', '.join(missing)} (have {', '.join(names) or 'none'})")
    for n in ("x", "y", "z", "relevancy"):
        if n in names and points.dtype[n].shape != ():
            count = int(np.prod(points.dtype[n].shape))
            raise ValueError(f"PointCloud2 field {n!r}: count {count}, expected 1 (one value per point)")
    xyz = np.stack([_field_as(points, n, "f4") for n in ("x", "y", "z")], axis=-1)
    rgb = None
    colour = "rgb" if "rgb" in names else "rgba" if "rgba" in names else None
    if colour is not None:
        field = points[colour]
        if field.dtype.itemsize != 4:
            raise ValueError(f"PointCloud2 field {colour!r}: expected a 4-byte packed colour, got {field.dtype}")
        # Reinterpret the bits (never convert the float value: packed colours are denormal floats).
        bits = np.ascontiguousarray(field).view(">u4" if msg.is_bigendian else "<u4")
        rgb = unpack_rgb(bits.astype(np.uint32))
    relevancy = _field_as(points, "relevancy", "f4") if "relevancy" in names else None
    return {"xyz": xyz, "rgb": rgb, "relevancy": relevancy}
