"""The 2D stage per keyframe: row maps point at the right fused embeddings; integration shares rows across views of a
tracked object, "without integration" does not."""

import numpy as np
import pytest
from conftest import HASH_DIM, make_fast_backend

from opennerf_core.backends.base import (
    Backend2D,
    ImageEncoder,
    MaskGenerator,
    PixelFeatureExtractor,
    RegionProposer,
    TextEncoder,
    Tracker,
)
from opennerf_core.fusion import fuse_embeddings
from opennerf_core.knowledge import UNTRACKED_KEY_BASE, KnowledgeBase, KnowledgeConfig, extract_knowledge
from opennerf_core.types import Frame
from opennerf_core.visibility import fusion_weights, mask_visibility

pytestmark = pytest.mark.usefixtures("torch_one_thread")

H, W, D = 12, 16, 8


# --- a scripted backend: each frame's masks, embeddings and tracker ids are given by the test ---

class Script:
    def __init__(self):
        self.masks: dict[tuple[int, str], np.ndarray] = {}  # (frame, level) -> [K, H, W]
        self.embeddings: dict[tuple[int, str], np.ndarray] = {}  # -> [K, D]
        self.ids: dict[tuple[int, str], np.ndarray] = {}  # -> [H, W]


class Proposer(RegionProposer):
    def __init__(self, s):
        self.s = s

    def propose(self, frame, level):
        k = len(self.s.masks.get((frame.index, level), []))
        return np.tile(np.array([[0, 0, W, H]], np.float32), (k, 1))


class Masks(MaskGenerator):
    def __init__(self, s):
        self.s = s
        self.current = None

    def segment(self, frame, boxes):
        return self.s.masks[(frame.index, self.s.level)]


class Encoder(ImageEncoder):
    embedding_dim = D

    def __init__(self, s):
        self.s = s

    def encode_masks(self, frame, masks):
        full = self.s.embeddings[(frame.index, self.s.level)]
        # The stage drops small masks before encoding: match the kept ones by content.
        all_masks = self.s.masks[(frame.index, self.s.level)]
        keep = [next(i for i, m in enumerate(all_masks) if np.array_equal(m, mk)) for mk in masks]
        return full[keep]


class Text(TextEncoder):
    embedding_dim = D

    def encode_text(self, texts):
        return np.eye(D, dtype=np.float32)[: len(texts)]


class Track(Tracker):
    def __init__(self, s):
        self.s = s

    def track(self, frame, level, masks, embeddings):
        return self.s.ids[(frame.index, level)]


class Pixels(PixelFeatureExtractor):
    embedding_dim = D

    def extract(self, frame):
        out = np.zeros((3, 4, D), np.float32)
        out[..., 0] = 1.0
        return out


class LevelProposer(Proposer):
    """Remembers the level being processed so the other scripted parts can look it up."""

    def propose(self, frame, level):
        self.s.level = level
        return super().propose(frame, level)


def scripted_backend(script):
    return Backend2D("scripted", LevelProposer(script), Masks(script), Encoder(script), Text(), Track(script),
                     Pixels())


def frame(index):
    return Frame(index=index, stamp_ns=index, rgb=np.zeros((H, W, 3), np.uint8), K=np.eye(3), pose_c2w=np.eye(4))


def box_mask(y0, y1, x0, x1):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def unit(v):
    v = np.asarray(v, np.float64)
    return (v / np.linalg.norm(v)).astype(np.float32)


@pytest.fixture
def two_views():
    """Two frames; at the object level a big mask (track 5) holding a small one (track 9) and, in frame 0 only, an
    untracked mask; part level: nothing."""
    rng = np.random.default_rng(0)
    s = Script()
    for fi in (0, 1):
        big, small = box_mask(0, 12, 0, 10), box_mask(2 + fi, 6 + fi, 2, 6)
        masks = [big, small]
        ids = np.zeros((H, W), np.int32)
        ids[big] = 5
        ids[small] = 9
        if fi == 0:
            masks.append(box_mask(0, 6, 11, 16))  # on untracked pixels
        s.masks[(fi, "object")] = np.stack(masks)
        s.embeddings[(fi, "object")] = np.stack([unit(rng.normal(size=D)) for _ in masks])
        s.ids[(fi, "object")] = ids
        s.masks[(fi, "part")] = np.zeros((0, H, W), bool)
        s.embeddings[(fi, "part")] = np.zeros((0, D), np.float32)
        s.ids[(fi, "part")] = np.zeros((H, W), np.int32)
    return s


def run(script, integration=True, min_mask_pixels=4, center=False):
    # Centring off by default here: these tests check the paper's plain fusion of the raw embeddings.
    kb = KnowledgeBase(KnowledgeConfig(integration=integration, min_mask_pixels=min_mask_pixels,
                                       center_embeddings=center))
    backend = scripted_backend(script)
    kn = [extract_knowledge(frame(i), backend, kb) for i in (0, 1)]
    return kb, kn


def test_rows_point_at_the_fused_embeddings_with_integration(two_views):
    kb, (k0, k1) = run(two_views)
    table = kb.dense_table("object", D)
    e0, e1 = two_views.embeddings[(0, "object")], two_views.embeddings[(1, "object")]
    small0 = box_mask(2, 6, 2, 6)
    big_only0 = box_mask(0, 12, 0, 10) & ~small0
    # Small masks are painted over large ones.
    assert len(np.unique(k0.rows["object"][small0])) == 1
    row_small, row_big = k0.rows["object"][small0][0], k0.rows["object"][big_only0][0]
    assert row_small != row_big and row_small > 0 and row_big > 0
    np.testing.assert_allclose(table[row_big], fuse_embeddings(np.stack([e0[0], e1[0]])), atol=1e-6)
    np.testing.assert_allclose(table[row_small], fuse_embeddings(np.stack([e0[1], e1[1]])), atol=1e-6)
    # Two views of one tracked object share a row.
    assert k1.rows["object"][box_mask(3, 7, 2, 6)][0] == row_small
    assert k1.rows["object"][0, 0] == row_big
    # The untracked mask keeps its own embedding under a key that is never a tracker id.
    row_untracked = k0.rows["object"][0, 12]
    assert row_untracked not in (0, row_small, row_big)
    np.testing.assert_allclose(table[row_untracked], e0[2], atol=1e-6)
    assert 0 not in k1.rows["object"][box_mask(0, 12, 0, 10)]
    assert k1.rows["object"][0, 12] == 0  # frame 1 has no mask there
    assert k0.track_ids["object"].tolist() == [5, 9, 0] and k0.num_masks["object"] == 3
    assert table[0].tolist() == [0.0] * D  # row 0 is "no mask"
    assert kb.tracked_objects() == 3


def test_centred_rows_fuse_the_embeddings_minus_their_mean(two_views):
    kb, (k0, k1) = run(two_views, center=True)
    table = kb.dense_table("object", D)
    e0, e1 = two_views.embeddings[(0, "object")], two_views.embeddings[(1, "object")]
    cfg = kb.config
    w0, w1 = (fusion_weights(mask_visibility(two_views.masks[(i, "object")], None), cfg.visibility_power,
                             cfg.visibility_floor) for i in (0, 1))
    mean = (w0 @ e0 + w1 @ e1) / (w0.sum() + w1.sum())  # the weighted mean of every crop embedding
    np.testing.assert_allclose(kb.table_center(), mean, atol=1e-6)
    row_small, row_untracked = k0.rows["object"][box_mask(2, 6, 2, 6)][0], k0.rows["object"][0, 12]
    np.testing.assert_allclose(table[row_small], fuse_embeddings(np.stack([e0[1], e1[1]]) - mean,
                                                                 np.array([w0[1], w1[1]])), atol=1e-6)
    np.testing.assert_allclose(table[row_untracked], fuse_embeddings((e0[2] - mean)[None]), atol=1e-6)
    # The per-pixel features' centre is the mean of every keyframe's cells.
    cells = np.concatenate([k.background.reshape(-1, D).astype(np.float64) for k in (k0, k1)])
    np.testing.assert_allclose(kb.background_center(), cells.mean(axis=0), atol=1e-6)
    # The centre survives the knowledge's state dict; a state without it (older checkpoints) has none.
    state = kb.state_dict()
    again = KnowledgeBase(kb.config)
    again.load_state_dict(state)
    np.testing.assert_allclose(again.background_center(), kb.background_center())
    np.testing.assert_allclose(again.dense_table("object", D), table)
    again.load_state_dict({k: v for k, v in state.items() if k != "background"})
    assert again.background_center() is None
    # Off: neither centre is used.
    plain, _ = run(two_views, center=False)
    assert plain.table_center() is None and plain.background_center() is None


def test_without_integration_every_mask_keeps_its_own_row(two_views):
    kb, (k0, k1) = run(two_views, integration=False)
    table = kb.dense_table("object", D)
    e0, e1 = two_views.embeddings[(0, "object")], two_views.embeddings[(1, "object")]
    r0, r1 = k0.rows["object"], k1.rows["object"]
    assert r0[0, 0] != r1[0, 0]  # the same tracked object, seen twice: two rows
    np.testing.assert_allclose(table[r0[0, 0]], e0[0], atol=1e-6)
    np.testing.assert_allclose(table[r1[0, 0]], e1[0], atol=1e-6)
    np.testing.assert_allclose(table[r1[4, 3]], e1[1], atol=1e-6)
    assert kb.num_rows("object") == 1 + 3 + 2
    assert kb.tracked_objects() == 5


def test_small_masks_are_ignored(two_views):
    kb, (k0, _) = run(two_views, min_mask_pixels=17)  # the 4x4 small mask (16 px) is dropped
    assert k0.num_masks["object"] == 2
    assert k0.rows["object"][3, 3] == k0.rows["object"][0, 0]  # the big mask shows through


def test_background_features_and_state_round_trip(two_views):
    kb, (k0, _) = run(two_views)
    assert k0.background.shape == (3, 4, D) and k0.background.dtype == np.float16
    restored = KnowledgeBase(kb.config)
    restored.load_state_dict(kb.state_dict())
    np.testing.assert_array_equal(restored.dense_table("object", D), kb.dense_table("object", D))
    assert restored.row_for("object", 5) == kb.row_for("object", 5)
    assert restored.num_rows("object") == kb.num_rows("object")
    assert restored.fresh_key() == kb.fresh_key() > UNTRACKED_KEY_BASE


# --- on the generated scene, with the simulated backend ---

def run_scene(small_scene, integration, n=4):
    frames, labels = small_scene
    backend = make_fast_backend(labels, clean=True)
    kb = KnowledgeBase(KnowledgeConfig(integration=integration))
    return frames[:n], kb, [extract_knowledge(f, backend, kb) for f in frames[:n]], labels


def interior(mask):
    """Pixels whose 4-neighbours share the mask (away from boundaries, where larger/smaller masks overlap)."""
    m = mask.copy()
    m[1:] &= mask[:-1]
    m[:-1] &= mask[1:]
    m[:, 1:] &= mask[:, :-1]
    m[:, :-1] &= mask[:, 1:]
    return m


def test_scene_rows_map_objects_to_their_fused_embedding(small_scene):
    frames, kb, kn, labels = run_scene(small_scene, integration=True)
    table = kb.dense_table("object", HASH_DIM)
    ids, fused = kb.table.table("object", kb.table_center())  # centred (the default) as the field distils them
    fused_of = dict(zip(ids.tolist(), fused, strict=True))
    seen = 0
    for f, k in zip(frames, kn):
        for oid in np.unique(f.gt_objects):
            if oid == 0:
                continue
            px = interior(f.gt_objects == oid)
            if px.sum() < 30:
                continue
            rows, counts = np.unique(k.rows["object"][px], return_counts=True)
            row = rows[np.argmax(counts)]
            # Clean tracker: the track id is the object id, and the row holds that track's fused embedding.
            np.testing.assert_allclose(table[row], fused_of[int(oid)], atol=1e-6)
            assert row == kb.row_for("object", int(oid))
            seen += 1
    assert seen >= 10


def test_scene_integration_shares_rows_across_views_and_its_absence_does_not(small_scene):
    frames, kb, kn, labels = run_scene(small_scene, integration=True)
    _, kb2, kn2, _ = run_scene(small_scene, integration=False)
    checked = 0
    for oid in labels.objects:
        views = [i for i, f in enumerate(frames) if interior(f.gt_objects == oid).sum() >= 30]
        if len(views) < 2:
            continue

        def main_row(k, i, oid=oid):
            return np.bincount(k.rows["object"][interior(frames[i].gt_objects == oid)]).argmax()

        assert len({main_row(kn[i], i) for i in views}) == 1, labels.objects[oid]
        assert len({main_row(kn2[i], i) for i in views}) == len(views), labels.objects[oid]
        checked += 1
    assert checked >= 3
    assert kb2.tracked_objects() > kb.tracked_objects()


# --- knowledge at camera resolution ---

def recording(backend):
    """Wrap the proposer so the test sees the frame sizes the 2D stage ran on."""
    seen = []
    propose = backend.proposer.propose

    def spy(frame, level):
        seen.append((frame.width, frame.height))
        return propose(frame, level)

    backend.proposer.propose = spy
    return seen


@pytest.mark.parametrize("knowledge_max_width", [80, 60])
def test_prepare_keyframe_runs_the_2d_stage_at_camera_resolution(small_scene, knowledge_max_width):
    from opennerf_core.imaging import resize_frame, resize_image
    from opennerf_core.knowledge import prepare_keyframe

    frames, labels = small_scene
    backend = make_fast_backend(labels, clean=True)
    seen = recording(backend)
    kb = KnowledgeBase(KnowledgeConfig())
    f = frames[2]  # 80x60
    train, kn = prepare_keyframe(f, backend, kb, knowledge_max_width=knowledge_max_width, train_max_width=40)
    assert set(seen) == {(knowledge_max_width, knowledge_max_width * 3 // 4)}  # 2D stage: camera res (or the cap)
    expected = resize_frame(f, 40)
    np.testing.assert_array_equal(train.rgb, expected.rgb)
    np.testing.assert_array_equal(train.K, expected.K)
    assert all(r.shape == (30, 40) and r.dtype == np.int32 for r in kn.rows.values())
    assert kn.background.shape[:2] == backend.pixel_features.grid_shape(30, 40)
    assert kn.background.dtype == np.float16
    norms = np.linalg.norm(kn.background.astype(np.float32), axis=-1)
    np.testing.assert_allclose(norms[norms > 0], 1.0, atol=2e-3)
    # Resampled ids stay ids: each object's training pixels point at its (clean-tracker) row.
    checked = 0
    for oid in np.unique(train.gt_objects):
        px = interior(train.gt_objects == oid)
        if oid == 0 or px.sum() < 15:
            continue
        rows, counts = np.unique(kn.rows["object"][px], return_counts=True)
        assert rows[np.argmax(counts)] == kb.row_for("object", int(oid))
        checked += 1
    assert checked >= 3
    # The maps are the knowledge-resolution maps, nearest-resampled.
    seen_frame = resize_frame(f, knowledge_max_width)
    kb2 = KnowledgeBase(KnowledgeConfig())
    full = extract_knowledge(seen_frame, make_fast_backend(labels, clean=True), kb2)
    np.testing.assert_array_equal(kn.rows["object"], resize_image(full.rows["object"], 40, 30, "nearest"))


def test_prepare_keyframe_keeps_a_frame_narrower_than_both_widths(small_scene):
    from opennerf_core.knowledge import prepare_keyframe

    frames, labels = small_scene
    backend = make_fast_backend(labels, clean=True)
    f = frames[0]
    train, kn = prepare_keyframe(f, backend, KnowledgeBase(KnowledgeConfig()), 640, 320)
    assert train is f and kn.rows["object"].shape == (60, 80)
    with pytest.raises(ValueError, match="knowledge_max_width"):
        prepare_keyframe(f, backend, KnowledgeBase(KnowledgeConfig()), 0, 320)


def test_engine_add_keyframe_uses_knowledge_max_width(small_scene):
    from conftest import tiny_field_config

    from opennerf_core.engine import Engine, EngineConfig

    frames, labels = small_scene
    backend = make_fast_backend(labels)
    seen = recording(backend)
    engine = Engine(EngineConfig(field=tiny_field_config(), device="cpu", train_max_width=40,
                                 knowledge_max_width=80), backend=backend)
    engine.set_labels(labels)
    kn = engine.add_keyframe(frames[1])
    assert set(seen) == {(80, 60)}
    assert engine.store.keyframes[0].frame.width == 40 and kn.rows["object"].shape == (30, 40)
