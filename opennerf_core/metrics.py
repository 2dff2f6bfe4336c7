"""Pixel-wise segmentation metrics of relevancy maps against ground-truth masks: AUPRC (average precision),
FPR at 95% TPR and AUROC. They match scikit-learn's ``average_precision_score`` and ``roc_auc_score`` (tested)."""

from __future__ import annotations

import numpy as np


def _curve(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Cumulative true/false positives at each distinct score, from the highest down."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel().astype(bool)
    if s.shape != y.shape:
        raise ValueError(f"scores and labels must have the same size, got {s.shape} and {y.shape}")
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    last = np.r_[np.flatnonzero(np.diff(s)), s.size - 1]  # last index of each distinct score
    tp = np.cumsum(y)[last]
    fp = (last + 1) - tp
    return tp.astype(np.float64), fp.astype(np.float64), int(y.sum()), int((~y).sum())


def auprc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Average precision: sum over thresholds of (R_n - R_{n-1}) P_n. NaN when there is no positive."""
    tp, fp, pos, _ = _curve(scores, labels)
    if pos == 0:
        return float("nan")
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def roc_curve(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tp, fp, pos, neg = _curve(scores, labels)
    tpr = np.r_[0.0, tp / max(pos, 1)]
    fpr = np.r_[0.0, fp / max(neg, 1)]
    return fpr, tpr


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (trapezoids). NaN when one class is absent."""
    _, _, pos, neg = _curve(scores, labels)
    if pos == 0 or neg == 0:
        return float("nan")
    fpr, tpr = roc_curve(scores, labels)
    return float(np.trapezoid(tpr, fpr))


def fpr_at_tpr(scores: np.ndarray, labels: np.ndarray, tpr_level: float = 0.95) -> float:
    """False-positive rate at the highest threshold whose true-positive rate reaches ``tpr_level``."""
    _, _, pos, neg = _curve(scores, labels)
    if pos == 0 or neg == 0:
        return float("nan")
    fpr, tpr = roc_curve(scores, labels)
    return float(fpr[np.argmax(tpr >= tpr_level - 1e-12)])


def segmentation_metrics(scores: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """{"auprc", "fpr95", "auroc"} of pooled pixels, as fractions in [0, 1]."""
    return {"auprc": auprc(scores, labels), "fpr95": fpr_at_tpr(scores, labels, 0.95), "auroc": auroc(scores, labels)}


def mean_metrics(per_query: dict[str, dict[str, float]]) -> dict[str, float]:
    keys = ("auprc", "fpr95", "auroc")
    out = {}
    for k in keys:
        vals = [m[k] for m in per_query.values() if k in m and np.isfinite(m[k])]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out
