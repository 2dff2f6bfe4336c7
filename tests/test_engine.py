"""The engine on a small generated scene: checkpoints answer identically, query errors are clear, snapshots are
reused, and the relevancy of views and points agrees with the field's decoded embeddings."""

import dataclasses
import tempfile
import threading
import time

import numpy as np
import pytest
import torch
from conftest import HASH_DIM, make_fast_backend, tiny_field_config

from opennerf_core.engine import Engine, EngineConfig, dataclass_from_dict, resize_frame, resolve_device
from opennerf_core.query import choose_level
from opennerf_core.training import TrainerConfig

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def engine_config(**overrides) -> EngineConfig:
    return EngineConfig(field=tiny_field_config(), trainer=TrainerConfig(rays_per_step=256), device="cpu",
                        **overrides)


def build_engine(small_scene, n_frames=5, steps=3, **overrides) -> Engine:
    frames, labels = small_scene
    engine = Engine(engine_config(**overrides), backend=make_fast_backend(labels))
    engine.set_labels(labels)
    for f in frames[1 : 1 + n_frames]:
        engine.add_keyframe(f)
    engine.train(steps)
    return engine


@pytest.fixture(scope="module")
def engine(small_scene) -> Engine:
    return build_engine(small_scene)


def test_engine_builds_a_field_and_a_surface_cloud(engine):
    assert engine.step_count == 3
    assert engine.model is not None and engine.model.embedding_dim == HASH_DIM
    assert len(engine.cloud) > 100
    box = engine.model.aabb.numpy()
    pts, _ = engine.cloud.arrays()
    assert np.all((pts >= box[0] - 1e-6) & (pts <= box[1] + 1e-6))  # inside the allocated blocks


# Checkpoints (round trip, refused pickles, validation, SIGKILL during save): tests/test_checkpoint.py.


@pytest.mark.parametrize(
    ("text", "level", "message"),
    [
        ("", "auto", "query text is empty"),
        ("   ", "auto", "query text is empty"),
        (None, "auto", "query text is empty"),
        ("x" * 501, "auto", "at most 500"),
        ("mug", "parts", "expected one of auto, object, part, background"),
        ("mug", "", "expected one of"),
    ],
)
def test_query_errors_are_clear(engine, text, level, message):
    with pytest.raises(ValueError, match=message):
        engine.query(text, level=level)


def test_query_answers_with_one_instance_of_the_points_above_the_threshold(engine):
    snap = engine.snapshot()
    t = engine.text_embedding("mug")
    qc = engine.config.query
    for level in ("object", "part"):
        res = engine.query("mug", level=level)
        rel = snap.point_relevancy(t, level)
        assert res.level_used == level
        assert res.found == (res.score >= qc.found_threshold)
        if res.found:  # the answer: points above the threshold, most relevant first, one connected instance
            assert len(res.points) >= qc.min_instance_points
            assert np.all(res.relevancy >= res.threshold) and np.all(np.diff(res.relevancy) <= 0)
            np.testing.assert_allclose(res.centroid, res.points.mean(axis=0), rtol=1e-6)
            assert res.box is not None
        else:
            assert len(res.points) == 0 and res.box is None and len(res.candidate_scores) == 0
        assert np.all(res.candidate_scores >= qc.found_threshold)
        assert res.max_relevancy == pytest.approx(float(rel.max()))
    auto = engine.query("mug")
    expected = choose_level(snap.point_relevancies(t, ("object", "part", "background")),
                            engine.config.query.part_min_pixels, snap.point_pixels(engine.cloud_voxel()))
    assert auto.level_used == expected
    top = engine.query("mug", level="object", max_points=10)
    assert len(top.points) == (10 if top.found else 0)
    strict = engine.query("mug", level="object", threshold=1e9)
    assert len(strict.points) == 0 and strict.threshold == 1e9
    # The relevancy image is of the latest keyframe's view.
    K, c2w, w, h, rgb = snap.latest_view
    assert auto.image.shape == (h, w) and auto.view_rgb.shape == (h, w, 3)
    assert np.isfinite(auto.image).any()


def test_pairwise_relevancy_lies_in_unit_range(engine):
    res = engine.query("mug", level="object", negatives=["object", "stuff"], threshold=0.5)
    assert np.all((res.relevancy >= 0.5) & (res.relevancy <= 1.0))


def test_point_relevancy_is_the_decoded_embedding_dot_text(engine):
    snap = engine.snapshot()
    t = engine.text_embedding("bowl")
    pts = torch.from_numpy(snap.points[:500])
    with torch.no_grad():
        ref = (engine.model.embed_heads["object"](engine.model.embedding_features(pts)) @ torch.from_numpy(t)).numpy()
    np.testing.assert_allclose(snap.point_relevancy(t, "object")[:500], ref, rtol=1e-4, atol=1e-5)


def test_view_relevancy_matches_the_decoded_embedding(engine, small_scene):
    frames, _ = small_scene
    f = resize_frame(frames[0], engine.config.train_max_width)
    rendered = engine.render_view(f.K, f.pose_c2w, f.width, f.height)
    assert rendered["rgb"].shape == (f.height, f.width, 3) and rendered["rgb"].dtype == np.uint8
    assert rendered["features"].shape == (f.height, f.width, engine.model.config.embed_channels)
    t = engine.text_embedding("bowl")
    rel = engine.view_relevancy(rendered, "bowl", "object")
    with torch.no_grad():
        emb = engine.model.decode_embedding(
            torch.from_numpy(rendered["features"].reshape(-1, rendered["features"].shape[-1])), "object",
            torch.from_numpy(rendered["opacity"].reshape(-1)), torch.from_numpy(rendered["directions"]),
        )
        rest = torch.from_numpy(1.0 - rendered["opacity"].reshape(-1))[:, None]
        env = engine.model.env_embedding_at(torch.from_numpy(rendered["directions"]), "object")
    # The rendered embedding less what the environment map adds for the part of each ray that hits nothing.
    ref = ((emb - rest * env).numpy() @ t).reshape(rel.shape)
    np.testing.assert_allclose(rel, ref, atol=1e-3)
    empty = {**rendered, "features": np.zeros_like(rendered["features"]), "opacity": np.zeros_like(rendered["opacity"])}
    assert np.all(engine.view_relevancy(empty, "bowl", "object") == 0.0)  # a ray that hits nothing: no evidence
    auto, level = engine.view_relevancy_auto(rendered, "bowl")
    assert level in ("object", "part", "background") and auto.shape == rel.shape


def test_auto_level_chooses_among_the_three_levels_in_views_and_clouds(engine, small_scene):
    """Views: choose_level over the rendered object, part and background relevancy (each pixel one pixel); clouds:
    over the points' relevancy, each point counting the pixels it covers in the latest keyframe. A background head
    made to answer every query best is chosen in both."""
    frames, _ = small_scene
    f = resize_frame(frames[0], engine.config.train_max_width)
    rendered = engine.render_view(f.K, f.pose_c2w, f.width, f.height)
    n = engine.config.query.part_min_pixels
    for text in ("bowl", "wheel", "table"):
        rels = {lv: engine.view_relevancy(rendered, text, lv) for lv in ("object", "part", "background")}
        auto, level = engine.view_relevancy_auto(rendered, text)
        assert level == choose_level(rels, n)
        np.testing.assert_array_equal(auto, rels[level])
    snap = engine.snapshot()
    pixels = snap.point_pixels(engine.cloud_voxel())
    K, c2w = snap.latest_view[:2]
    d = np.linalg.norm(snap.points - c2w[:3, 3], axis=1)
    np.testing.assert_allclose(pixels, (K[0, 0] * engine.cloud_voxel() / np.maximum(d, 0.05)) ** 2, rtol=1e-4)
    assert snap.point_pixels(engine.cloud_voxel()) is pixels  # once per snapshot
    # The background head's embedding made the query text itself, scaled up: its maximum beats every other level's.
    t = engine.text_embedding("wheel")
    head = engine.model.embed_heads["background"]
    saved = head.weight.detach().clone(), head.bias.detach().clone()
    try:
        with torch.no_grad():
            head.weight.zero_()
            head.bias.copy_(torch.from_numpy(10.0 * t))
        engine._snapshot = None
        assert engine.query("wheel", render_image=False).level_used == "background"
        assert engine.view_relevancy_auto(rendered, "wheel")[1] == "background"
    finally:
        with torch.no_grad():
            head.weight.copy_(saved[0])
            head.bias.copy_(saved[1])
        engine._snapshot = None


def test_background_level_queries_answer(engine):
    res = engine.query("table", level="background")
    assert res.level_used == "background"
    rel = engine.snapshot().point_relevancy(engine.text_embedding("table"), "background")
    assert res.max_relevancy == pytest.approx(float(rel.max()))


def test_snapshot_is_reused_until_training_moves_on(small_scene):
    engine = build_engine(small_scene, n_frames=2, steps=1)
    s1 = engine.snapshot()
    assert engine.snapshot() is s1
    engine.train_step()
    assert engine.snapshot(max_age_steps=1) is s1
    s2 = engine.snapshot()
    assert s2 is not s1 and s2.step == engine.step_count
    # While another thread holds the engine (a training step), a query takes the previous snapshot, at once.
    engine.train_step()
    held, release = threading.Event(), threading.Event()

    def hold():
        with engine.lock:
            held.set()
            release.wait(10)

    th = threading.Thread(target=hold)
    th.start()
    held.wait(10)
    try:
        assert engine.snapshot() is s2
    finally:
        release.set()
        th.join()
    assert engine.snapshot() is not s2


def test_snapshots_reuse_feature_arrays_no_query_holds(small_scene):
    engine = build_engine(small_scene, n_frames=2, steps=1)
    held = engine.snapshot()  # array A
    kept = held.features.copy()
    row = held.features[3]  # a view of the features holds A as well
    del held
    for _ in range(4):
        engine.train_step()
        snap = engine.snapshot()
        assert not np.shares_memory(snap.features, row)  # never A while it is held
    np.testing.assert_array_equal(row, kept[3])
    # A, and two that alternate: a snapshot's array is free once the next one has replaced it.
    assert engine._feature_buffers.allocated == 3
    del row, snap
    engine.train_step()
    snap = engine.snapshot()
    assert engine._feature_buffers.allocated == 3
    np.testing.assert_array_equal(snap.features, engine._take_snapshot().features)  # filled, nothing stale


def test_feature_buffers_hand_out_an_array_again_once_free():
    from opennerf_core.snapshots import FeatureBuffers

    pool = FeatureBuffers(keep=2)
    a = pool.take(100, 4)
    b = pool.take(100, 4)
    assert not np.shares_memory(a, b) and pool.allocated == 2
    del a
    c = pool.take(90, 4)  # a's array, free again
    assert pool.allocated == 2 and c.shape == (90, 4)
    d = pool.take(100, 4)  # both held: a new one, not kept
    assert pool.allocated == 3 and not np.shares_memory(d, b) and not np.shares_memory(d, c)
    del b, c, d
    big = pool.take(1000, 4)  # larger than any: one free array is replaced
    assert pool.allocated == 4 and big.shape == (1000, 4)
    assert pool.take(5, 8).shape == (5, 8)  # other channels


def test_snapshot_every_refreshes_from_the_training_thread(small_scene):
    engine = build_engine(small_scene, n_frames=2, steps=4, snapshot_every=2)
    assert engine._snapshot is not None and engine._snapshot.step == 4
    assert engine.snapshot() is engine._snapshot


def test_no_keyframes_is_a_clear_error(small_scene):
    _, labels = small_scene
    engine = Engine(engine_config(), backend=make_fast_backend(labels))
    with pytest.raises(RuntimeError, match="add at least one"):
        engine.train(1)


def test_resize_frame(small_scene):
    frames, _ = small_scene
    f = frames[0]
    small = resize_frame(f, 40)
    assert small.rgb.shape == (30, 40, 3) and small.depth.shape == (30, 40)
    # Pixel centres at integers: the image's edges stay put, so cx' = (cx + 0.5) / 2 - 0.5.
    assert small.K[0, 0] == pytest.approx(f.K[0, 0] / 2) and small.K[0, 2] == pytest.approx((f.K[0, 2] + 0.5) / 2 - 0.5)
    assert set(np.unique(small.gt_objects)) <= set(np.unique(f.gt_objects))  # nearest: no blended ids
    assert resize_frame(f, 80) is f


def test_resolve_device_and_config_round_trip():
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")
    cfg = engine_config(scene_box=(-1.0, -1.0, 0.0, 1.0, 1.0, 1.0))
    back = dataclass_from_dict(EngineConfig, {**dataclasses.asdict(cfg), "from_the_future": 1})
    assert back == cfg


def test_relevancy_images_reuse_the_views_z_buffer_until_the_cloud_changes(small_scene):
    from opennerf_core.answering import SEE_THROUGH_RADIUS
    from opennerf_core.surface import splat_points

    frames, _ = small_scene
    engine = build_engine(small_scene, n_frames=2, steps=1)
    f = frames[0]
    view = (f.K, f.pose_c2w, f.width, f.height)

    def uncached(result, snap):
        rel = snap.point_relevancy(engine.text_embedding("mug"), result.level_used)
        return splat_points(snap.points, rel, snap.colors, f.K, f.pose_c2w, f.width, f.height,
                            occlusion_radius=SEE_THROUGH_RADIUS)[0]

    snap = engine.snapshot()
    version = snap.cloud_version
    first = engine.query("mug", view=view, snapshot=snap)
    again = engine.query("bowl", view=view, snapshot=snap)
    assert len(engine._splats._cache) == 1  # one view, one z-buffer, two texts
    np.testing.assert_allclose(first.image, uncached(first, snap), rtol=1e-5, atol=1e-6)
    assert np.isnan(again.image).sum() == np.isnan(first.image).sum()
    # A new keyframe changes the cloud: the next query's z-buffer is rebuilt for the new points.
    engine.add_keyframe(frames[4])
    engine.train(1)
    snap = engine.snapshot()
    assert snap.cloud_version > version
    later = engine.query("mug", view=view, snapshot=snap)
    np.testing.assert_allclose(later.image, uncached(later, snap), rtol=1e-5, atol=1e-6)
    assert len(engine._splats._cache) == 2


def test_a_waiting_keyframe_gets_the_lock_before_the_next_training_step(small_scene):
    """Engine.locked() is served ahead of train_step: a training loop that re-takes the lock at once cannot starve
    the 2D stage or a snapshot."""
    engine = build_engine(small_scene, n_frames=2, steps=1)
    seen = []

    def waiter():
        with engine.locked():
            seen.append(("waiter", engine.step_count))

    def trainer():
        engine.train_step()
        seen.append(("trainer", engine.step_count))

    engine.lock.acquire()
    a = threading.Thread(target=waiter)
    a.start()
    deadline = time.monotonic() + 10
    while engine._waiting == 0 and time.monotonic() < deadline:
        time.sleep(0.001)
    b = threading.Thread(target=trainer)
    b.start()
    time.sleep(0.05)  # the trainer is now at the lock too
    engine.lock.release()
    a.join(10)
    b.join(10)
    assert seen == [("waiter", 1), ("trainer", 2)]


def test_text_embeddings_are_a_bounded_lru_encoded_once_per_text(engine, monkeypatch):
    """Parallel queries share one cache: a text is encoded once however many threads ask for it at once, the cache
    keeps the most recently asked texts up to its bound, and an evicted text is encoded again."""
    encoder = engine.backend.text_encoder
    calls = []
    real = encoder.encode_text

    def counting(texts):
        calls.extend(texts)
        time.sleep(0.01)  # wide enough for the other threads to arrive while it encodes
        return real(texts)

    monkeypatch.setattr(encoder, "encode_text", counting)
    monkeypatch.setattr(engine.texts, "size", 4)
    engine.texts.clear()
    out = [None] * 8
    threads = [threading.Thread(target=lambda i=i: out.__setitem__(i, engine.text_embedding("lru mug")))
               for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert calls == ["lru mug"] and all(np.array_equal(o, out[0]) for o in out)
    for text in ("a", "b", "c", "lru mug", "d"):  # "lru mug" asked again: most recent, kept
        engine.text_embedding(text)
    assert engine.texts.cached_texts() == ["b", "c", "lru mug", "d"]
    engine.text_embedding("a")  # evicted: encoded again
    assert calls == ["lru mug", "a", "b", "c", "d", "a"] and len(engine.texts.cached_texts()) == 4


def test_parallel_queries_on_one_snapshot_answer_as_one_at_a_time(engine, small_scene):
    """The node answers queries in parallel on the snapshot; answers from threads equal the serial ones, and the
    canonical negatives' relevancies are computed once per snapshot."""
    from concurrent.futures import ThreadPoolExecutor

    from opennerf_core.query import DEFAULT_NEGATIVES

    frames, _ = small_scene
    f = frames[0]
    view = (f.K, f.pose_c2w, f.width, f.height)
    snap = engine.snapshot()
    texts = ["mug", "bowl", "toy car", "book", "mug", "a red thing"]
    serial = [engine.query(t, view=view, snapshot=snap) for t in texts]
    # the default negatives, once per level that auto chose, and reused by every later query of the snapshot
    keys = {(r.level_used, DEFAULT_NEGATIVES) for r in serial}
    computed = {k: snap._memo[k] for k in keys}
    with ThreadPoolExecutor(4) as pool:
        parallel = list(pool.map(lambda t: engine.query(t, view=view, snapshot=snap), texts))
    assert all(snap._memo[k] is v for k, v in computed.items())
    for a, b in zip(serial, parallel, strict=True):
        assert (a.text, a.level_used, a.found) == (b.text, b.level_used, b.found)
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.image, b.image)
        assert a.score == b.score


def test_a_snapshot_taken_by_training_is_prepared_for_queries(small_scene):
    """Every snapshot_every steps the training thread takes a snapshot and computes what the first queries on it
    would: the negatives' relevancies per level, the points' pixels and the latest view's splat index; a query on
    it answers as on an unprepared copy."""
    from opennerf_core.answering import AUTO_LEVELS
    from opennerf_core.query import DEFAULT_NEGATIVES

    engine = build_engine(small_scene, n_frames=3, steps=1, snapshot_every=2)
    engine.train_step()  # step 2: a snapshot
    snap = engine._snapshot
    assert snap is not None and snap.step == 2
    levels = [lv for lv in AUTO_LEVELS if lv in engine.config.field.levels]
    assert all((lv, DEFAULT_NEGATIVES) in snap._memo for lv in levels)
    assert ("pixels", float(engine.cloud_voxel())) in snap._memo
    K, c2w, w, h = snap.latest_view[:4]
    cached = engine._splats.index(snap, K, c2w, int(w), int(h))
    assert engine._splats.index(snap, K, c2w, int(w), int(h)) is cached
    fresh = dataclasses.replace(snap, _memo={}, cloud_version=-1)  # nothing cached for it
    for text in ("mug", "bowl"):
        a, b = engine.query(text, snapshot=snap), engine.query(text, snapshot=fresh)
        assert (a.level_used, a.found, a.score) == (b.level_used, b.found, b.score)
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.image, b.image)


def test_a_field_without_depth_gets_coarse_density_levels_and_one_with_depth_does_not(small_scene):
    frames, labels = small_scene
    with_depth = build_engine(small_scene, n_frames=3, steps=1)
    assert len(with_depth.model.density_coarse) == 0
    assert "distortion" not in with_depth.trainer.last_losses  # distortion_loss_weight 0 with depth
    assert "free_space" not in with_depth.trainer.last_losses  # free_space_loss_weight 0 with depth
    engine = Engine(engine_config(triangulate=False), backend=make_fast_backend(labels))
    engine.set_labels(labels)
    for f in frames[1:4]:
        engine.add_keyframe(dataclasses.replace(f, depth=None))
    engine.train(2)
    assert engine.trainer.last_losses["distortion"] > 0  # distortion_loss_weight_without_depth
    factors = engine.config.field.density_coarse_factors_without_depth
    assert [g.factor for g in engine.model.density_coarse] == list(factors)
    assert engine.config.field.density_coarse_factors == ()  # the engine's config itself is unchanged
    with tempfile.TemporaryDirectory() as tmp:
        engine.save_checkpoint(f"{tmp}/c.safetensors")
        loaded = Engine.load_checkpoint(f"{tmp}/c.safetensors", backend=make_fast_backend(labels))
    pts = torch.rand(50, 3) * 0.3
    torch.testing.assert_close(loaded.model.density(pts), engine.model.density(pts), rtol=0, atol=0)


def test_a_config_saved_before_a_nested_option_existed_takes_its_parents_default():
    from opennerf_core.engine_config import config_to_dict

    data = config_to_dict(EngineConfig())
    for key in ("occupancy_bins", "num_proposal", "proposal_floor"):  # written before the sampler without depth
        del data["trainer"]["sampling"][key]
    del data["trainer"]["sampling_without_depth"]
    config = dataclass_from_dict(EngineConfig, data)
    assert config.trainer.sampling == TrainerConfig().sampling  # the plain sampler of a field with depth
    assert config.trainer.sampling.num_proposal == 0 and config.trainer.sampling_without_depth.num_proposal > 0
    assert config == EngineConfig()
