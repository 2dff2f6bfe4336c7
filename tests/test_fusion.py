"""fuse_embeddings and FusedTable against direct sum / |sum| computations."""

import threading

import numpy as np
import pytest

from opennerf_core.fusion import FusedTable, fuse_embeddings


def _unit_rows(rng, n, d):
    x = rng.standard_normal((n, d))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_fuse_embeddings_is_normalised_sum():
    rng = np.random.default_rng(0)
    e = _unit_rows(rng, 7, 16)
    s = e.sum(axis=0)
    fused = fuse_embeddings(e)
    assert fused.dtype == np.float32 and fused.shape == (16,)
    np.testing.assert_allclose(fused, s / np.linalg.norm(s), rtol=1e-6, atol=1e-6)
    w = rng.uniform(0.1, 2.0, 7)
    sw = (e * w[:, None]).sum(axis=0)
    np.testing.assert_allclose(fuse_embeddings(e, w), sw / np.linalg.norm(sw), atol=1e-6)


def test_fuse_embeddings_zero_sum_is_flagged_without_warning():
    e = np.array([[1.0, 0.0], [-1.0, 0.0]])
    with np.errstate(all="raise"):
        fused, valid = fuse_embeddings(e, return_valid=True)
    assert not valid and np.all(fused == 0)
    assert fuse_embeddings(np.array([[0.0, 2.0]]), return_valid=True)[1]


def test_incremental_table_equals_direct_fusion_in_any_order():
    rng = np.random.default_rng(1)
    d, n = 12, 200
    levels = rng.choice(["object", "part"], n)
    ids = rng.integers(1, 9, n)
    ids[rng.random(n) < 0.1] = 0  # untracked: never fused
    emb = _unit_rows(rng, n, d)
    weights = rng.uniform(0.2, 1.5, n)
    expected = {}
    for lv, tid, e, w in zip(levels, ids, emb, weights):
        if tid:
            expected.setdefault((lv, int(tid)), []).append((e, w))

    for trial in range(3):
        table = FusedTable(d)
        order = rng.permutation(n)
        cuts = np.sort(rng.choice(np.arange(1, n), size=10, replace=False))
        versions = [table.version]
        for chunk in np.split(order, cuts):
            for lv in ("object", "part"):
                sel = chunk[levels[chunk] == lv]
                table.add(lv, ids[sel], emb[sel], weights=weights[sel] if trial else None)
                versions.append(table.version)
        assert all(b >= a for a, b in zip(versions, versions[1:])) and versions[-1] > versions[0]
        for lv in ("object", "part"):
            got_ids, got = table.table(lv)
            want_ids = sorted(t for (l2, t) in expected if l2 == lv)
            np.testing.assert_array_equal(got_ids, want_ids)
            assert got.dtype == np.float32 and got.shape == (len(want_ids), d)
            counts = table.counts(lv)
            for row, tid in enumerate(want_ids):
                vecs = np.array([e * (w if trial else 1.0) for e, w in expected[(lv, tid)]])
                s = vecs.sum(axis=0)
                np.testing.assert_allclose(got[row], s / np.linalg.norm(s), atol=1e-6)
                np.testing.assert_allclose(table.embedding(lv, tid), got[row], atol=1e-7)
                assert counts[row] == len(expected[(lv, tid)])


def test_repeated_ids_in_one_batch_accumulate():
    table = FusedTable()
    table.add("object", np.array([3, 3, 3]), np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    np.testing.assert_allclose(table.embedding("object", 3), np.array([2.0, 1.0]) / np.sqrt(5), atol=1e-7)
    assert table.dim == 2 and table.counts("object").tolist() == [3]
    assert ("object", 3) in table and ("object", 4) not in table and ("part", 3) not in table


def test_untracked_only_batch_changes_nothing():
    table = FusedTable(3)
    v = table.version
    assert table.add("object", np.array([0, 0]), np.ones((2, 3))) == 0
    assert table.version == v and table.table("object")[0].size == 0
    assert table.table("part")[1].shape == (0, 3)


def test_state_dict_round_trip_through_npz(tmp_path):
    rng = np.random.default_rng(2)
    table = FusedTable(8)
    table.add("object", rng.integers(1, 5, 30), _unit_rows(rng, 30, 8))
    table.add("part", rng.integers(10, 14, 20), _unit_rows(rng, 20, 8), weights=rng.random(20))
    state = table.state_dict()
    assert all(isinstance(v, np.ndarray) for v in state.values())
    np.savez(tmp_path / "t.npz", **state)
    with np.load(tmp_path / "t.npz", allow_pickle=False) as loaded:
        back = FusedTable.from_state_dict(dict(loaded))
    assert back.version == table.version and back.levels == table.levels and back.dim == 8
    for lv in table.levels:
        for a, b in zip(table.table(lv), back.table(lv)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(table.counts(lv), back.counts(lv))
    # The restored table keeps accumulating exactly like the original.
    more = _unit_rows(rng, 5, 8)
    table.add("object", np.arange(1, 6), more)
    back.add("object", np.arange(1, 6), more)
    np.testing.assert_array_equal(table.table("object")[1], back.table("object")[1])


def test_from_state_dict_rejects_bad_state():
    state = FusedTable(4).state_dict()
    del state["levels"]
    with pytest.raises(ValueError, match="levels"):
        FusedTable.from_state_dict(state)
    table = FusedTable(4)
    table.add("object", np.array([1]), np.ones((1, 4)))
    state = table.state_dict()
    state["object/sums"] = np.ones((1, 3))
    with pytest.raises(ValueError, match="object"):
        FusedTable.from_state_dict(state)


def test_snapshot_is_immutable_and_detached():
    table = FusedTable(2)
    table.add("object", np.array([1]), np.array([[1.0, 0.0]]))
    snap = table.snapshot()
    table.add("object", np.array([1, 2]), np.array([[0.0, 1.0], [0.0, 1.0]]))
    assert snap.version < table.version
    ids, emb = snap.table("object")
    np.testing.assert_array_equal(ids, [1])
    np.testing.assert_allclose(snap.embedding("object", 1), [1.0, 0.0])
    with pytest.raises(ValueError):
        emb[0, 0] = 5.0
    with pytest.raises(KeyError):
        snap.embedding("object", 2)
    assert snap.table("part")[1].shape == (0, 2)


def test_add_errors_name_the_input():
    table = FusedTable(4)
    with pytest.raises(ValueError, match="embeddings must be"):
        table.add("object", np.array([1, 2]), np.ones((3, 4)))
    with pytest.raises(ValueError, match="D = 5"):
        table.add("object", np.array([1]), np.ones((1, 5)))
    with pytest.raises(ValueError, match="weights"):
        table.add("object", np.array([1]), np.ones((1, 4)), weights=np.ones(2))
    with pytest.raises(KeyError, match="track 7"):
        table.embedding("object", 7)


def test_concurrent_adds_lose_nothing():
    table = FusedTable(4)
    rng = np.random.default_rng(3)
    batches = [(rng.integers(1, 6, 50), _unit_rows(rng, 50, 4)) for _ in range(8)]

    def work(batch):
        for i in range(0, 50, 5):
            table.add("object", batch[0][i : i + 5], batch[1][i : i + 5])
            table.snapshot()

    threads = [threading.Thread(target=work, args=(b,)) for b in batches]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert table.counts("object").sum() == 400
    all_ids = np.concatenate([b[0] for b in batches])
    all_emb = np.concatenate([b[1] for b in batches])
    for tid in range(1, 6):
        s = all_emb[all_ids == tid].sum(axis=0)
        np.testing.assert_allclose(table.embedding("object", tid), s / np.linalg.norm(s), atol=1e-6)
