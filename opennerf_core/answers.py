"""An answer as plain JSON (replay's answers.json, `opennerf query`'s output line, batch summaries)."""

from __future__ import annotations

import math

from opennerf_core.engine import QueryResult


def _rounded(values, digits: int = 4) -> list[float]:
    return [round(float(v), digits) for v in values]


def answer_json(result: QueryResult) -> dict:
    """found / score / level / centroid / box / candidates of an answer (centroid and box are null when not
    found; max_relevancy is null when the map has no point)."""
    box = result.box
    return {
        "query": result.text,
        "found": bool(result.found),
        "score": round(float(result.score), 4),
        "level_used": result.level_used,
        "num_points": int(len(result.points)),
        "max_relevancy": round(result.max_relevancy, 4) if math.isfinite(result.max_relevancy) else None,
        "centroid": _rounded(result.centroid) if result.found else None,
        "box": None if box is None else {"center": _rounded(box.center), "size": _rounded(box.size),
                                         "quaternion_xyzw": _rounded(box.quaternion_xyzw(), 6)},
        "candidates": [{"centroid": _rounded(c), "score": round(float(s), 4)}
                       for c, s in zip(result.candidate_centroids, result.candidate_scores)],
    }


__all__ = ["answer_json"]
