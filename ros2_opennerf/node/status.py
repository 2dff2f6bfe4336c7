"""``~/status``: one std_msgs/String JSON every ``status_period_s``: what came in, what was refused and why
(``rejected``: reason -> count), keyframes, training and readiness."""

from __future__ import annotations

import json

from std_msgs.msg import String


class StatusMixin:
    """The status of the node."""

    @property
    def ready(self) -> bool:
        if self.engine.model is None:
            return False
        return self.loaded_from_checkpoint or self.engine.step_count >= self._params["ready_steps"]

    def status(self) -> dict:
        e = self.engine
        losses = e.trainer.last_losses if e.trainer is not None else {}
        stats = self.assembler.stats()
        with self._guard_lock:
            c, rejected, warnings = dict(self.counters), dict(self.rejected), sum(self.warning_counts.values())
        return {
            "frames_received": c.get("frames_received", 0),
            "frames_assembled": c.get("frames_assembled", 0),
            "keyframes": len(e.store),
            "keyframes_selected": c.get("keyframes_selected", 0),
            "keyframes_dropped": c.get("keyframes_dropped_at_cap", 0) + c.get("keyframes_dropped_behind", 0),
            "keyframes_skipped_without_depth": c.get("keyframes_skipped_without_depth", 0),
            "keyframe_queue": self._keyframes.qsize(),
            "keyframe_memory_mb": round(self.buffer.nbytes / 2**20, 2),
            "objects_tracked": e.kb.tracked_objects(),
            "map_memory_mb": round(e.map.memory_bytes() / 2**20, 1),
            "map_reserved_mb": round(e.map.reserved_bytes() / 2**20, 1),
            "map_blocks": 0 if e.model is None else e.model.blocks.num_blocks,
            "map_points": len(e.cloud),
            "map_blocks_evicted": e.map.evicted_blocks,
            "map_points_dropped": e.map.cloud_points_dropped,
            "training_steps": e.step_count,
            "training": self.can_train(),
            "loss": float(losses.get("loss", float("nan"))),
            "psnr": float(losses.get("psnr", float("nan"))),
            "ready": self.ready,
            "queries": c.get("queries", 0),
            "dropped": dict(stats.dropped),
            "rejected": rejected,
            "warnings": warnings,
        }

    def publish_status(self) -> None:
        self.status_pub.publish(String(data=json.dumps(self.status(), allow_nan=True)))
