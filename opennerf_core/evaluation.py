"""Held-out evaluation: render each held-out view once, score every query against its ground-truth mask (pooled
pixels over views), and write the heat maps and overlays a person looks at."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opennerf_core.engine import Engine, QueryResult, resize_frame
from opennerf_core.metrics import mean_metrics, segmentation_metrics
from opennerf_core.outputs import heatmap, overlay, safe_name, write_ply, write_png
from opennerf_core.types import Frame, SceneLabels


@dataclass
class QuerySpec:
    """A query and, for evaluation, the ground-truth ids (objects or parts) it should segment."""

    text: str
    gt_ids: list[int] = field(default_factory=list)
    kind: str = "custom"
    """"label": an object label against its own mask (these make the reported mean); "custom": any other query."""


def parse_query_gt(spec: str, labels: SceneLabels) -> QuerySpec:
    """"TEXT=ID[,ID...]": each item is a numeric id or the name of an annotated object or part."""
    if "=" not in spec:
        raise ValueError(f"--query-gt {spec!r}: expected TEXT=ID[,ID...] (ids or label names)")
    text, _, ids_text = spec.rpartition("=")
    text = text.strip()
    if not text:
        raise ValueError(f"--query-gt {spec!r}: the query text is empty")
    by_name: dict[str, list[int]] = {}
    for gid, name in labels.objects.items():
        by_name.setdefault(name.lower(), []).append(gid)
    for gid, (name, _obj) in labels.parts.items():
        by_name.setdefault(name.lower(), []).append(gid)
    ids: list[int] = []
    for item in (s.strip() for s in ids_text.split(",")):
        if not item:
            continue
        if item.isdigit():
            ids.append(int(item))
        elif item.lower() in by_name:
            ids.extend(by_name[item.lower()])
        else:
            known = ", ".join(sorted(by_name)) or "none (the bag has no labels)"
            raise ValueError(f"--query-gt {spec!r}: {item!r} is neither an id nor a label; labels: {known}")
    if not ids:
        raise ValueError(f"--query-gt {spec!r}: no ids given")
    return QuerySpec(text, ids)


def default_queries(labels: SceneLabels) -> list[QuerySpec]:
    """Every object label, against its own mask."""
    return [QuerySpec(name, [gid], kind="label") for gid, name in sorted(labels.objects.items())]


def gt_mask(frame: Frame, ids: list[int]) -> np.ndarray | None:
    """[H, W] bool union of the given object / part ids, or None when the frame has no annotation for them."""
    masks = []
    for ann in (frame.gt_objects, frame.gt_parts):
        if ann is not None:
            masks.append(np.isin(ann, ids))
    if not masks:
        return None
    return np.logical_or.reduce(masks)


@dataclass
class Evaluation:
    per_query: dict[str, dict] = field(default_factory=dict)
    mean: dict[str, float] = field(default_factory=dict)
    """over the object-label queries"""
    mean_custom: dict[str, float] = field(default_factory=dict)
    """over the other queries that have ground truth (paraphrases, parts)"""

    def to_json(self) -> dict:
        return {"queries": self.per_query, "mean": self.mean, "mean_custom": self.mean_custom}


def evaluate(
    engine: Engine,
    frames: list[Frame],
    queries: list[QuerySpec],
    labels: SceneLabels,
    out_dir: Path | None = None,
    progress: bool = False,
    max_images_per_query: int | None = None,
) -> Evaluation:
    """Score queries on held-out frames; write relevancy heat maps and overlays under ``out_dir/images``."""
    frames = [resize_frame(f, engine.config.train_max_width) for f in frames]
    scores: dict[str, list[np.ndarray]] = {q.text: [] for q in queries}
    truths: dict[str, list[np.ndarray]] = {q.text: [] for q in queries}
    levels: dict[str, Counter] = {q.text: Counter() for q in queries}
    # Mean relevancy of each annotated object, to see which object a query ranks first.
    obj_scores: dict[str, dict[int, list[float]]] = {q.text: {} for q in queries}
    iterator = frames
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(frames, desc="evaluating held-out views", unit="view", dynamic_ncols=True)
    for vi, frame in enumerate(iterator):
        rendered = engine.render_view(frame.K, frame.pose_c2w, frame.width, frame.height)
        if out_dir is not None:
            write_png(out_dir / "images" / f"view{frame.index:04d}_rgb_rendered.png", rendered["rgb"])
        for q in queries:
            rel, level = engine.view_relevancy_auto(rendered, q.text)
            levels[q.text][level] += 1
            mask = gt_mask(frame, q.gt_ids) if q.gt_ids else None
            if mask is not None:
                scores[q.text].append(rel.ravel())
                truths[q.text].append(mask.ravel())
            if frame.gt_objects is not None:
                for gid in np.unique(frame.gt_objects):
                    if gid == 0:
                        continue
                    sel = frame.gt_objects == gid
                    obj_scores[q.text].setdefault(int(gid), []).append(float(rel[sel].mean()))
            if out_dir is not None and (max_images_per_query is None or vi < max_images_per_query):
                stem = f"{safe_name(q.text)}_view{frame.index:04d}"
                write_png(out_dir / "images" / f"{stem}_relevancy.png", heatmap(rel))
                thr = float(np.median(rel) + 0.5 * (rel.max() - np.median(rel)))
                write_png(out_dir / "images" / f"{stem}_overlay.png", overlay(frame.rgb, rel, threshold=thr))
    result = Evaluation()
    for q in queries:
        entry: dict = {"level": levels[q.text].most_common(1)[0][0] if levels[q.text] else "object", "kind": q.kind}
        if scores[q.text]:
            s = np.concatenate(scores[q.text])
            y = np.concatenate(truths[q.text])
            if y.any():
                entry.update(segmentation_metrics(s, y))
        if obj_scores[q.text]:
            means = {gid: float(np.mean(v)) for gid, v in obj_scores[q.text].items()}
            top = max(means, key=means.get)
            entry["top_object"] = labels.objects.get(top, str(top))
            entry["top_object_id"] = top
            if q.gt_ids:
                entry["ranked_first"] = bool(top in q.gt_ids or labels.parts.get(q.gt_ids[0], ("", -1))[1] == top)
        result.per_query[q.text] = entry
    scored = {k: v for k, v in result.per_query.items() if "auprc" in v}
    result.mean = mean_metrics({k: v for k, v in scored.items() if v["kind"] == "label"})
    result.mean_custom = mean_metrics({k: v for k, v in scored.items() if v["kind"] != "label"})
    return result


def write_query_result(result: QueryResult, out_dir: Path, stem: str | None = None) -> dict[str, Path]:
    """Write a query's segmented cloud (PLY) and, when it has one, its relevancy image and overlay (PNG)."""
    stem = stem or safe_name(result.text)
    paths = {"cloud": out_dir / f"{stem}.ply"}
    write_ply(paths["cloud"], result.points, result.colors, result.relevancy)
    if result.image is not None:
        img = np.nan_to_num(result.image, nan=float(np.nanmin(result.image)) if np.isfinite(result.image).any() else 0)
        paths["relevancy"] = out_dir / f"{stem}_relevancy.png"
        write_png(paths["relevancy"], heatmap(img))
        if result.view_rgb is not None:
            paths["overlay"] = out_dir / f"{stem}_overlay.png"
            write_png(paths["overlay"], overlay(result.view_rgb, img, threshold=result.threshold))
    return paths
