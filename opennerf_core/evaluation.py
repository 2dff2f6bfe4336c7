"""Held-out evaluation: render each held-out view once, score every query against its ground-truth mask (pooled
pixels over views) and the rendered colour and depth against the recording (PSNR, SSIM, depth AbsRel), and write the
heat maps and overlays a person looks at."""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opennerf_core.engine import Engine, QueryResult, resize_frame
from opennerf_core.image_quality import mean_view_quality, view_quality
from opennerf_core.metrics import mean_metrics, segmentation_metrics
from opennerf_core.outputs import heatmap, overlay, safe_name, write_ply, write_png
from opennerf_core.pose_refinement import align_view
from opennerf_core.query import decomposition_threshold
from opennerf_core.training import sampling_for
from opennerf_core.types import Frame, SceneLabels


@dataclass
class QuerySpec:
    """A query and, for evaluation, the ground-truth ids (objects or parts) it should segment."""

    text: str
    gt_ids: list[int] = field(default_factory=list)
    kind: str = "custom"
    """"paraphrase": another phrasing of an object (a second name or a short description from the scene's
    ``aliases``, never seen by the simulated backend) against the object's mask: these make the reported mean when
    the scene has them; "label": an object's own label (reported apart; the mean when the scene has no aliases);
    "part": a part's label or paraphrase against the masks of every part of that name; "custom": any other."""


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
            gid = int(item)
            known_ids = set(labels.objects) | set(labels.parts)
            if known_ids and gid not in known_ids:  # without labels in the bag, any id of the gt images is taken
                raise ValueError(f"--query-gt {spec!r}: id {gid} is not an annotated object or part; ids: "
                                 + ", ".join(f"{i}={labels.objects.get(i) or labels.parts[i][0]}"
                                             for i in sorted(known_ids)))
            ids.append(gid)
        elif item.lower() in by_name:
            ids.extend(by_name[item.lower()])
        else:
            known = ", ".join(sorted(by_name)) or "none (the bag has no labels)"
            raise ValueError(f"--query-gt {spec!r}: {item!r} is neither an id nor a label; labels: {known}")
    if not ids:
        raise ValueError(f"--query-gt {spec!r}: no ids given")
    return QuerySpec(text, ids)


def default_queries(labels: SceneLabels, parts: bool = True) -> list[QuerySpec]:
    """Every object's paraphrases (``labels.aliases``) and its label, against the object's mask; with ``parts``,
    every part name and its paraphrases against the masks of all parts of that name. A text that two objects
    share (or that is another object's label) is left out: it has no single answer."""
    objects = sorted(labels.objects.items())
    owners: dict[str, set[int]] = {}
    for gid, name in objects:
        for text in (name, *labels.aliases.get(gid, ())):
            owners.setdefault(text.strip().lower(), set()).add(gid)
    queries = [QuerySpec(text, [gid], kind="paraphrase") for gid, _name in objects
               for text in labels.aliases.get(gid, ()) if len(owners[text.strip().lower()]) == 1]
    queries += [QuerySpec(name, [gid], kind="label") for gid, name in objects if len(owners[name.lower()]) == 1]
    if parts:
        by_name: dict[str, list[int]] = {}
        for pid, (name, _obj) in sorted(labels.parts.items()):
            by_name.setdefault(name, []).append(pid)
        taken = {q.text.lower() for q in queries} | set(owners)
        for name, pids in by_name.items():
            texts = [name, *dict.fromkeys(a for pid in pids for a in labels.aliases.get(pid, ()))]
            queries += [QuerySpec(t, pids, kind="part") for t in dict.fromkeys(texts) if t.lower() not in taken]
    return queries


def gt_mask(frame: Frame, ids: list[int]) -> np.ndarray | None:
    """[H, W] bool union of the given object / part ids, or None when the frame has no annotation for them."""
    masks = []
    for ann in (frame.gt_objects, frame.gt_parts):
        if ann is not None:
            masks.append(np.isin(ann, ids))
    if not masks:
        return None
    return np.logical_or.reduce(masks)


def view_record(frame: Frame) -> dict:
    """A view as :func:`render_relevancy` takes it and a checkpoint stores it (``Engine.extra_views``): index, K,
    c2w, width, height and the recorded rgb ([H, W, 3] uint8, the overlays' background)."""
    return {"index": int(frame.index), "K": np.asarray(frame.K, np.float64).copy(),
            "c2w": np.asarray(frame.pose_c2w, np.float64).copy(), "width": frame.width, "height": frame.height,
            "rgb": np.ascontiguousarray(frame.rgb, dtype=np.uint8)}


def held_out_views(engine: Engine, frames: list[Frame]) -> list[dict]:
    """The views :func:`evaluate` renders for ``frames`` (downscaled as training is), as :func:`view_record` dicts."""
    return [view_record(resize_frame(f, engine.config.train_max_width)) for f in frames]


def aligned_frame(engine: Engine, frame: Frame) -> tuple[Frame, dict[str, float]]:
    """``frame`` with its pose refined against the engine's field from its own colour and depth (:func:`align_view`:
    for views whose poses were estimated, see :mod:`opennerf_core.pose_refinement`), and how far it moved."""
    model = engine.ensure_field()
    small = resize_frame(frame, engine.config.train_max_width)  # the field's resolution (a pose has none)
    with engine.locked():
        c2w, info = align_view(model, sampling_for(model, engine.config.trainer), small.K, small.pose_c2w,
                               small.rgb, small.depth, engine.config.trainer.pose, engine.device,
                               seed=int(frame.index))
    return dataclasses.replace(frame, pose_c2w=c2w), info


def render_relevancy(
    engine: Engine,
    view: dict,
    texts: list[str],
    out_dir: Path | None = None,
    level: str = "auto",
    query_images: bool = True,
) -> dict[str, tuple[np.ndarray, str, dict[str, Path]]]:
    """Volume-render one view and each text's relevancy on it (level "auto": the paper's part-level rule).

    With ``out_dir`` it writes ``images/viewNNNN_rgb_rendered.png`` and (``query_images``) each text's heat map and
    overlay on the view's rgb, ``images/<text>_viewNNNN_relevancy.png`` / ``_overlay.png``. Returns text ->
    (relevancy [H, W], level used, paths written).
    """
    rendered = render_view_record(engine, view, out_dir)
    return relevancy_on_rendered(engine, rendered, view, texts, out_dir, level, query_images)


def render_view_record(engine: Engine, view: dict, out_dir: Path | None = None) -> dict[str, np.ndarray]:
    """Volume-render a :func:`view_record` view (``Engine.render_view``'s dict); with ``out_dir`` also write its
    colour as ``images/viewNNNN_rgb_rendered.png``."""
    rendered = engine.render_view(view["K"], view["c2w"], int(view["width"]), int(view["height"]))
    if out_dir is not None:
        write_png(out_dir / "images" / f"view{int(view['index']):04d}_rgb_rendered.png", rendered["rgb"])
    return rendered


def relevancy_on_rendered(
    engine: Engine,
    rendered: dict[str, np.ndarray],
    view: dict,
    texts: list[str],
    out_dir: Path | None = None,
    level: str = "auto",
    query_images: bool = True,
) -> dict[str, tuple[np.ndarray, str, dict[str, Path]]]:
    """Each text's relevancy on an already rendered view, as :func:`render_relevancy` returns it."""
    index = int(view["index"])
    images = out_dir / "images" if out_dir is not None else None
    out = {}
    for text in texts:
        if level == "auto":
            rel, used = engine.view_relevancy_auto(rendered, text)
        else:
            rel, used = engine.view_relevancy(rendered, text, level), level
        paths: dict[str, Path] = {}
        if images is not None and query_images:
            stem = f"{safe_name(text)}_view{index:04d}"
            paths = {"relevancy": images / f"{stem}_relevancy.png", "overlay": images / f"{stem}_overlay.png"}
            write_png(paths["relevancy"], heatmap(rel))
            thr = decomposition_threshold(rel, 0.5)  # the overlay marks the upper half of the range
            write_png(paths["overlay"], overlay(view["rgb"], rel, threshold=thr))
        out[text] = (rel, used, paths)
    return out


@dataclass
class Evaluation:
    per_query: dict[str, dict] = field(default_factory=dict)
    mean: dict[str, float] = field(default_factory=dict)
    """the headline: over the object paraphrase queries, or over the object labels when there are none
    (``mean_of`` says which)"""
    mean_of: str = "paraphrase"
    mean_labels: dict[str, float] = field(default_factory=dict)
    """over the object-label queries"""
    mean_parts: dict[str, float] = field(default_factory=dict)
    """over the part queries"""
    mean_custom: dict[str, float] = field(default_factory=dict)
    """over the other queries that have ground truth (given with ``--query-gt``)"""
    views: dict = field(default_factory=dict)
    """held-out image quality: ``{"psnr", "ssim", "depth_abs_rel", "per_view": [...]}`` (means over the views;
    depth only where the views have it), see :func:`opennerf_core.image_quality.mean_view_quality`"""

    def to_json(self) -> dict:
        return {"queries": self.per_query, "mean": self.mean, "mean_of": self.mean_of, "mean_labels": self.mean_labels,
                "mean_parts": self.mean_parts, "mean_custom": self.mean_custom, "views": self.views}


def evaluate(
    engine: Engine,
    frames: list[Frame],
    queries: list[QuerySpec],
    labels: SceneLabels,
    out_dir: Path | None = None,
    progress: bool = False,
    max_images_per_query: int | None = None,
) -> Evaluation:
    """Score queries and the rendered colour and depth on held-out frames (each view is rendered once); write the
    rendered colour, relevancy heat maps and overlays under ``out_dir/images``."""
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
    per_view: list[dict] = []
    for vi, frame in enumerate(iterator):
        with_images = max_images_per_query is None or vi < max_images_per_query
        view = view_record(frame)
        rendered = render_view_record(engine, view, out_dir)
        per_view.append({"index": int(frame.index), **view_quality(rendered, frame.rgb, frame.depth)})
        answers = relevancy_on_rendered(engine, rendered, view, [q.text for q in queries], out_dir,
                                        query_images=with_images)
        for q in queries:
            rel, level, _paths = answers[q.text]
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
    result = Evaluation(views=mean_view_quality(per_view))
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
    def of(kind: str) -> dict[str, float]:
        return mean_metrics({k: v for k, v in scored.items() if v["kind"] == kind})

    result.mean_labels, result.mean_parts, result.mean_custom = of("label"), of("part"), of("custom")
    paraphrases = of("paraphrase")
    result.mean_of = "paraphrase" if any(v["kind"] == "paraphrase" for v in scored.values()) else "label"
    result.mean = paraphrases if result.mean_of == "paraphrase" else result.mean_labels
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
