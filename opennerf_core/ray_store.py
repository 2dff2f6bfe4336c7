"""The training set: every keyframe (its frame and what the 2D stage made of it) as stacked tensors with room to grow
(:class:`RayStore`), which the trainer draws its rays from."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from opennerf_core.knowledge import KeyframeKnowledge
from opennerf_core.types import Frame


@dataclass
class Keyframe:
    """A training view: the frame (possibly resized) and what the 2D stage made of it."""

    frame: Frame
    knowledge: KeyframeKnowledge


def _torch_dtype(a: np.ndarray) -> torch.dtype:
    return torch.from_numpy(np.empty(0, a.dtype)).dtype


class RayStore:
    """All keyframes as stacked tensors with room to grow: a new keyframe is written into its slot (the capacity
    grows by a quarter when full, ``GROWTH``), so adding one costs that keyframe's copy, not a re-stack of the whole
    training set.

    On the CPU the stored keyframes' arrays become views of their slots (one copy of each array in memory);
    on a GPU the stored keyframes keep their own host arrays.
    """

    GROWTH = 0.25
    """Fraction of the capacity added when the slots run out (at least 8). Doubling reserved up to twice what the
    training set holds: a node at its 300 keyframes (2 MB each without depth at 200x150) held 512 slots, 0.4 GB
    never used, and took them in one step of 1 GB."""

    def __init__(self, levels: tuple[str, ...], device: torch.device) -> None:
        self.levels = levels
        self.device = device
        self.keyframes: list[Keyframe] = []
        self._slots: dict[str, Tensor] = {}
        self.depth_version = 0
        """Incremented when sparse depth is set (the trainer re-lists the pixels that have a depth target)."""
        self.removed_poses: list[tuple[int, np.ndarray]] = []
        """(stamp_ns, camera-to-world pose) of every keyframe removed (at the keyframe cap), for the trajectory."""

    @staticmethod
    def _arrays(keyframe: Keyframe) -> dict[str, np.ndarray]:
        f, kn = keyframe.frame, keyframe.knowledge
        out = {
            "rgb": f.rgb,
            "K": np.asarray(f.K, np.float32),
            "c2w": np.asarray(f.pose_c2w, np.float32),
            "bg": kn.background,
            "depth": np.asarray(f.depth, np.float32) if f.depth is not None else np.full(f.rgb.shape[:2], np.nan,
                                                                                          np.float32),
            # Sensor depth counts fully; sparse depth (triangulated) comes with its own per-pixel weights later.
            "depth_weight": np.isfinite(np.asarray(f.depth, np.float32)).astype(np.float32) if f.depth is not None
            else np.zeros(f.rgb.shape[:2], np.float32),
            # Where the target is a dense surface measurement (sensor or stereo), not a triangulated point.
            "depth_dense": np.isfinite(np.asarray(f.depth, np.float32)) if f.depth is not None
            else np.zeros(f.rgb.shape[:2], bool),
            # Where the target is a bounding plane's depth (engine_geometry.update_bounding_planes), not a measurement.
            "depth_plane": np.zeros(f.rgb.shape[:2], bool),
            # The pose correction and its Adam state (pose_refinement.PoseAdam), zero until training moves it.
            "pose": np.zeros((4, 6), np.float32),
        }
        for level, rows in kn.rows.items():
            out[f"rows_{level}"] = rows
        return {k: np.ascontiguousarray(v) for k, v in out.items()}

    def add(self, keyframe: Keyframe) -> None:
        arrays = self._arrays(keyframe)
        n = len(self.keyframes)
        if n:
            ref = self.keyframes[0].frame
            if keyframe.frame.rgb.shape != ref.rgb.shape:
                raise ValueError(
                    f"keyframe {keyframe.frame.index}: image size {keyframe.frame.rgb.shape[:2]} differs from the "
                    f"training set's {ref.rgb.shape[:2]}"
                )
            for key, a in arrays.items():
                slot = self._slots.get(key)
                if slot is None or tuple(slot.shape[1:]) != a.shape or slot.dtype != _torch_dtype(a):
                    got = "missing" if slot is None else f"{tuple(slot.shape[1:])} {slot.dtype}"
                    raise ValueError(f"keyframe {keyframe.frame.index}: {key} is {a.shape} {a.dtype}, expected the "
                                     f"training set's {got}")
            if set(arrays) != set(self._slots):
                raise ValueError(f"keyframe {keyframe.frame.index}: levels {sorted(keyframe.knowledge.rows)} differ "
                                 "from the training set's")
        capacity = self.capacity
        if n == capacity:
            self._grow(capacity + max(8, int(np.ceil(self.GROWTH * capacity))), arrays)
        for key, a in arrays.items():
            slot = self._slots[key][n]
            if slot.device.type == "cpu":
                slot.numpy()[...] = a
            else:  # torch wants a writable array to wrap (bag messages decode to read-only ones)
                slot.copy_(torch.from_numpy(a if a.flags.writeable else a.copy()))
        self.keyframes.append(keyframe)
        self._repoint(n)

    def _grow(self, capacity: int, like: dict[str, np.ndarray]) -> None:
        n = len(self.keyframes)
        slots = {}
        for key, a in like.items():
            t = torch.empty((capacity, *a.shape), dtype=_torch_dtype(a), device=self.device)
            if key in self._slots:
                t[:n].copy_(self._slots[key][:n])
            slots[key] = t
        self._slots = slots
        self._repoint(0)

    def _repoint(self, start: int) -> None:
        """Make the stored keyframes from ``start`` on view their slots (CPU only)."""
        if self.device.type != "cpu":
            return
        view = {key: t.numpy() for key, t in self._slots.items()}
        for i in range(start, len(self.keyframes)):
            kf = self.keyframes[i]
            f, kn = kf.frame, kf.knowledge
            frame = replace(f, rgb=view["rgb"][i], depth=view["depth"][i] if f.depth is not None else None)
            rows = {level: view[f"rows_{level}"][i] for level in kn.rows}
            self.keyframes[i] = Keyframe(frame, replace(kn, rows=rows, background=view["bg"][i]))

    def remove(self, position: int) -> Keyframe:
        n = len(self.keyframes)
        kf = self.keyframes[position]
        if self.device.type == "cpu":  # the slot is overwritten below: hand back a keyframe that owns its arrays
            frame = replace(kf.frame, rgb=kf.frame.rgb.copy(),
                            depth=kf.frame.depth.copy() if kf.frame.depth is not None else None)
            kf = Keyframe(frame, replace(kf.knowledge, rows={lv: r.copy() for lv, r in kf.knowledge.rows.items()},
                                         background=kf.knowledge.background.copy()))
        for t in self._slots.values():  # one slot at a time: a clone of the tail would take the whole store again
            for i in range(position, n - 1):
                t[i].copy_(t[i + 1])
        self.depth_version += 1
        self.keyframes.pop(position)
        self._repoint(position)
        self.removed_poses.append((kf.frame.stamp_ns, np.array(kf.frame.pose_c2w, dtype=np.float64)))
        return kf

    def trajectory(self) -> tuple[list[int], list[np.ndarray]]:
        """Stamps (ns) and camera-to-world poses of every keyframe the store has held, removed ones included,
        in stamp order."""
        held = [(kf.frame.stamp_ns, kf.frame.pose_c2w) for kf in self.keyframes]
        rows = sorted(self.removed_poses + held, key=lambda r: r[0])
        return [r[0] for r in rows], [r[1] for r in rows]

    def __len__(self) -> int:
        return len(self.keyframes)

    @property
    def capacity(self) -> int:
        """Slots reserved (filled or not)."""
        return next(iter(self._slots.values())).shape[0] if self._slots else 0

    def set_sparse_depth(self, position: int, depth: np.ndarray, weight: np.ndarray,
                         dense: np.ndarray | None = None) -> None:
        """Give a keyframe without sensor depth sparse depth targets (NaN where unknown) with per-pixel weights
        in [0, 1] (triangulated points, DS-NeRF style); ``dense`` (bool, default none) marks the pixels whose target
        is a dense measurement (stereo) rather than a triangulated point. The frame itself keeps ``depth`` None."""
        self._slots["depth"][position].copy_(torch.from_numpy(np.ascontiguousarray(depth, np.float32)))
        self._slots["depth_weight"][position].copy_(torch.from_numpy(np.ascontiguousarray(weight, np.float32)))
        mask = np.zeros(np.shape(depth), bool) if dense is None else np.asarray(dense, bool) & np.isfinite(depth)
        self._slots["depth_dense"][position].copy_(torch.from_numpy(np.ascontiguousarray(mask)))
        self._slots["depth_plane"][position].zero_()
        self.depth_version += 1

    def measured_depth(self, position: int) -> np.ndarray:
        """[H, W] a keyframe's depth targets without the bounding planes' (NaN where none)."""
        d = self._slots["depth"][position].cpu().numpy()
        return np.where(self._slots["depth_plane"][position].cpu().numpy(), np.nan, d)

    def plane_depth_pixels(self) -> int:
        """How many pixels of all keyframes have a bounding plane's depth as their target."""
        return int(self._slots["depth_plane"][: len(self.keyframes)].sum()) if self._slots else 0

    def set_plane_depth(self, position: int, depth: np.ndarray, weight: float) -> int:
        """Replace a keyframe's bounding-plane depth targets (``depth`` [H, W], NaN where none) with weight
        ``weight``: the previous ones are cleared, the new ones fill only pixels without a measured target (they
        count as dense). Returns how many pixels got one."""
        plane = self._slots["depth_plane"][position]
        d, w = self._slots["depth"][position], self._slots["depth_weight"][position]
        d[plane] = float("nan")
        w[plane] = 0.0
        self._slots["depth_dense"][position][plane] = False
        new = torch.from_numpy(np.ascontiguousarray(depth, np.float32)).to(d.device)
        fill = torch.isfinite(new) & ~torch.isfinite(d)
        d[fill], w[fill] = new[fill], float(weight)
        self._slots["depth_dense"][position][fill] = True
        plane.copy_(fill)
        self.depth_version += 1
        return int(fill.sum())

    def stacked(self) -> dict[str, Tensor]:
        """name -> [N, ...] views of the filled slots (valid until the next add or remove)."""
        n = len(self.keyframes)
        if n == 0:
            raise RuntimeError("no keyframes stored")
        return {key: t[:n] for key, t in self._slots.items()}
