"""AUPRC, FPR@95TPR and AUROC against scikit-learn on random inputs (with ties), and their NaN cases."""

import numpy as np
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score
from sklearn.metrics import roc_curve as sk_roc_curve

from opennerf_core.metrics import auprc, auroc, fpr_at_tpr, mean_metrics, roc_curve, segmentation_metrics


def random_case(seed: int, n: int, ties: bool):
    rng = np.random.default_rng(seed)
    labels = rng.random(n) < rng.uniform(0.05, 0.6)
    labels[0], labels[1] = True, False  # both classes present
    scores = rng.normal(size=n) + 0.8 * labels
    if ties:
        scores = np.round(scores, 1)  # many equal scores, across both classes
    return scores, labels


def sk_fpr_at_tpr(scores, labels, level=0.95):
    fpr, tpr, _ = sk_roc_curve(labels, scores, drop_intermediate=False)
    return float(fpr[np.argmax(tpr >= level - 1e-12)])


@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("seed", range(8))
def test_metrics_match_sklearn(seed, ties):
    scores, labels = random_case(seed, n=300 + 97 * seed, ties=ties)
    assert auprc(scores, labels) == pytest.approx(average_precision_score(labels, scores), abs=1e-6)
    assert auroc(scores, labels) == pytest.approx(roc_auc_score(labels, scores), abs=1e-6)
    assert fpr_at_tpr(scores, labels, 0.95) == pytest.approx(sk_fpr_at_tpr(scores, labels, 0.95), abs=1e-12)
    assert fpr_at_tpr(scores, labels, 0.5) == pytest.approx(sk_fpr_at_tpr(scores, labels, 0.5), abs=1e-12)


def test_all_scores_tied_and_image_shaped_inputs():
    rng = np.random.default_rng(1)
    labels = rng.random((20, 30)) < 0.3
    scores = np.zeros((20, 30), np.float32)
    assert auprc(scores, labels) == pytest.approx(average_precision_score(labels.ravel(), scores.ravel()), abs=1e-6)
    assert auroc(scores, labels) == pytest.approx(0.5, abs=1e-12)
    assert fpr_at_tpr(scores, labels) == pytest.approx(1.0)
    # Images (2D) are pooled like their flattened pixels.
    s2 = rng.random((20, 30))
    assert auprc(s2, labels) == pytest.approx(average_precision_score(labels.ravel(), s2.ravel()), abs=1e-6)


def test_roc_curve_matches_sklearn_points():
    scores, labels = random_case(3, 200, ties=True)
    fpr, tpr = roc_curve(scores, labels)
    sk_fpr, sk_tpr, _ = sk_roc_curve(labels, scores, drop_intermediate=False)
    np.testing.assert_allclose(fpr, sk_fpr, atol=1e-12)
    np.testing.assert_allclose(tpr, sk_tpr, atol=1e-12)


def test_perfect_and_inverted_rankings():
    labels = np.array([0, 0, 1, 1, 1, 0], bool)
    good = labels.astype(float) + 0.01 * np.arange(6)
    assert auprc(good, labels) == pytest.approx(1.0)
    assert auroc(good, labels) == pytest.approx(1.0)
    assert fpr_at_tpr(good, labels) == pytest.approx(0.0)
    assert auroc(-good, labels) == pytest.approx(0.0)
    assert fpr_at_tpr(-good, labels) == pytest.approx(1.0)


def test_nan_when_a_class_is_missing():
    scores = np.array([0.1, 0.5, 0.9])
    no_pos = np.zeros(3, bool)
    no_neg = np.ones(3, bool)
    assert np.isnan(auprc(scores, no_pos))
    assert np.isnan(auroc(scores, no_pos))
    assert np.isnan(fpr_at_tpr(scores, no_pos))
    assert auprc(scores, no_neg) == pytest.approx(1.0)  # precision is 1 everywhere, as in sklearn
    assert np.isnan(auroc(scores, no_neg))
    assert np.isnan(fpr_at_tpr(scores, no_neg))


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match="same size"):
        auprc(np.zeros(4), np.zeros(5, bool))


def test_segmentation_metrics_and_mean():
    scores, labels = random_case(0, 500, ties=False)
    m = segmentation_metrics(scores, labels)
    assert set(m) == {"auprc", "fpr95", "auroc"}
    assert all(0.0 <= v <= 1.0 for v in m.values())
    mean = mean_metrics({"a": {"auprc": 0.2, "fpr95": 0.4, "auroc": 0.6},
                         "b": {"auprc": 0.4, "fpr95": float("nan"), "auroc": 0.8},
                         "c": {"level": "object"}})
    assert mean["auprc"] == pytest.approx(0.3)
    assert mean["fpr95"] == pytest.approx(0.4)  # NaN entries are left out of the mean
    assert mean["auroc"] == pytest.approx(0.7)
    assert np.isnan(mean_metrics({})["auprc"])
