"""Answers that can say "not here": the found decision (the query's rank against the found vocabulary) in a real
embedding space (all-MiniLM-L6-v2), one answer per instance, the others as candidates."""

import numpy as np
import pytest

from opennerf_core.backends.base import Backend2D
from opennerf_core.backends.minilm import shared_minilm_encoder
from opennerf_core.engine import Engine, EngineConfig, Snapshot
from opennerf_core.query import group_instances


def text_only_backend() -> Backend2D:
    """Only the text encoder: these tests query hand-built snapshots, no 2D stage runs."""
    return Backend2D("text-only", None, None, None, shared_minilm_encoder(), None, None)


def blob(centre, n=300, radius=0.04, seed=0):
    rng = np.random.default_rng(seed)
    return np.asarray(centre) + rng.normal(0.0, radius / 2, (n, 3))


@pytest.fixture(scope="module")
def scene():
    """A table with a mug, a bowl and a second mug; each point's embedding is its object's (noisy) embedding, as a
    trained field renders it."""
    enc = shared_minilm_encoder()
    names = ["table", "mug", "bowl", "mug"]
    rng = np.random.default_rng(1)
    table = np.column_stack([rng.uniform(-0.6, 0.6, 4000), rng.uniform(-0.4, 0.4, 4000), np.zeros(4000)])
    parts = [table, blob([-0.3, 0.1, 0.05]), blob([0.0, -0.15, 0.05], seed=1), blob([0.35, 0.2, 0.05], seed=2)]
    points = np.concatenate(parts).astype(np.float32)
    emb = enc.encode_text(names)
    feats = np.concatenate([emb[i] + rng.normal(0, 0.01, (len(p), emb.shape[1])) for i, p in enumerate(parts)])
    feats = (feats / np.linalg.norm(feats, axis=1, keepdims=True)).astype(np.float32)
    D = emb.shape[1]
    heads = {lv: (np.eye(D, dtype=np.float32), np.zeros(D, np.float32)) for lv in ("object", "part", "background")}
    snap = Snapshot(0, points, np.zeros((len(points), 3), np.uint8), feats, heads, None)
    engine = Engine(EngineConfig(device="cpu"), backend=text_only_backend())
    return engine, snap, parts


def r_threshold(scene) -> float:
    return scene[0].config.query.found_threshold


def ask(scene, text):
    engine, snap, _ = scene
    return engine.query(text, level="object", render_image=False, snapshot=snap)


@pytest.mark.parametrize("text", ["giraffe", "toothbrush", "umbrella", "bicycle", "electric guitar"])
def test_an_object_that_is_not_there_is_not_found(scene, text):
    r = ask(scene, text)
    assert not r.found and r.score < r_threshold(scene)
    assert len(r.points) == 0 and r.box is None and len(r.candidate_scores) == 0


@pytest.mark.parametrize("text,which", [("bowl", 2), ("salad bowl", 2), ("table", 0)])
def test_present_objects_and_paraphrases_are_found_at_their_place(scene, text, which):
    r = ask(scene, text)
    _, _, parts = scene
    assert r.found and r.score >= r_threshold(scene)
    assert np.linalg.norm(r.centroid - parts[which].mean(axis=0)) < 0.05
    assert r.box is not None


def test_two_mugs_are_one_answer_and_one_candidate_not_a_box_spanning_both(scene):
    _, _, parts = scene
    r = ask(scene, "coffee mug")
    assert r.found
    mugs = [parts[1].mean(axis=0), parts[3].mean(axis=0)]
    d = [np.linalg.norm(r.centroid - m) for m in mugs]
    assert min(d) < 0.05
    assert r.box.size.max() < 0.2  # one mug, not the 0.7 m between them
    assert len(r.candidate_centroids) == 1 and r.candidate_scores[0] >= r_threshold(scene)
    other = mugs[int(np.argmax(d))]
    assert np.linalg.norm(r.candidate_centroids[0] - other) < 0.05


def test_instances_are_connected_regions():
    a, b = blob([0, 0, 0], n=100), blob([0.5, 0, 0], n=100, seed=3)
    labels = group_instances(np.concatenate([a, b]), cell=0.03)
    assert len(set(labels[:100])) == 1 and len(set(labels[100:])) == 1 and labels[0] != labels[100]
    assert len(group_instances(np.zeros((0, 3)), 0.03)) == 0


def test_touching_pieces_of_one_object_are_one_answer_and_objects_apart_stay_apart():
    from opennerf_core.query import Instance, merge_touching

    # One mug split by the tracker into two fused objects (two touching halves), another mug 0.5 m away.
    left, right, other = blob([0, 0, 0], n=100), blob([0.04, 0, 0], n=100, seed=1), blob([0.5, 0, 0], n=100, seed=2)
    points = np.concatenate([left, right, other])
    rel = np.concatenate([np.full(100, 0.9), np.full(100, 0.8), np.full(100, 0.7)])
    pieces = [Instance(np.arange(k * 100, (k + 1) * 100), float(rel[k * 100]), points[k * 100:(k + 1) * 100].mean(0),
                       score=s) for k, s in enumerate([1.0, 0.99, 0.995])]
    merged = merge_touching(points, pieces, rel, cell=0.03)
    assert len(merged) == 2
    mug = merged[0]
    assert sorted(mug.indices.tolist()) == list(range(200)) and mug.score == 1.0
    np.testing.assert_allclose(mug.centroid, points[:200].mean(0))
    assert sorted(merged[1].indices.tolist()) == list(range(200, 300))
    assert merge_touching(points, pieces[:1], rel, 0.03) == pieces[:1] and merge_touching(points, [], rel, 0.03) == []


def test_median_lower_bound_lies_below_the_median_in_95_percent_of_samples():
    from opennerf_core.query import median_lower_bound

    rng = np.random.default_rng(0)
    for n in (12, 40, 400):
        below = np.mean([median_lower_bound(sample) <= 0.0 for sample in rng.normal(0.0, 1.0, (10_000, n))])
        assert 0.94 <= below <= 0.99, (n, below)
    v = rng.normal(0.0, 1.0, 10_000)
    assert np.median(v) - 0.05 < median_lower_bound(v) <= np.median(v)


def test_a_few_points_with_a_higher_median_rank_below_an_object_of_hundreds():
    from opennerf_core.query import rank_instances

    # A floater of 30 points in front of a camera, a little more relevant on median than the object of 600 points.
    obj, floater = blob([0, 0, 0], n=600), blob([0, 0.6, 0.4], n=30, seed=4)
    points = np.concatenate([obj, floater])
    from scipy.stats import norm

    def spread(median, n):  # n values spread as a normal of sd 0.08 around ``median``
        return median + 0.08 * norm.ppf((np.arange(n) + 0.5) / n)

    rel = np.concatenate([spread(0.80, 600), spread(0.815, 30)])
    assert np.median(rel[600:]) > np.median(rel[:600])
    ranked = rank_instances(points, np.arange(len(points)), rel, cell=0.03, min_points=10)
    assert [len(inst.indices) for inst in ranked] == [600, 30]


def test_the_answer_is_the_instance_the_query_names_best_and_a_less_relevant_neighbour_stays_apart():
    from opennerf_core.query import Instance, by_score, merge_touching

    # "toy car": the teddy bear's instance has the higher cosine, the toy car's the better vocabulary rank.
    bear, car = blob([0, 0, 0], n=200), blob([2.0, 0, 0], n=100, seed=1)
    points = np.concatenate([bear, car])
    pieces = [Instance(np.arange(200), 0.34, bear.mean(0), score=0.989),
              Instance(np.arange(200, 300), 0.31, car.mean(0), score=0.994)]
    assert by_score(pieces)[0] is pieces[1]
    # An alarm clock beside a laptop that the query describes far less (margins 0.35 and 0.10 above 0.55): two answers.
    clock, laptop = blob([0, 0, 0], n=150), blob([0.05, 0, 0], n=400, seed=2)
    points = np.concatenate([clock, laptop])
    rel = np.concatenate([np.full(150, 0.90), np.full(400, 0.65)])
    pieces = [Instance(np.arange(150), 0.90, clock.mean(0), score=1.0),
              Instance(np.arange(150, 550), 0.65, laptop.mean(0), score=1.0)]
    merged = merge_touching(points, pieces, rel, cell=0.03, threshold=0.55)
    assert len(merged) == 2 and merged[0] is pieces[0]
    # The same neighbour scoring alike (0.85) is a piece of the same object.
    rel[150:] = 0.85
    pieces[1].relevancy = 0.85
    assert len(merge_touching(points, pieces, rel, cell=0.03, threshold=0.55)) == 1
