"""When keyframes without sensor depth join the surface cloud with rendered depth, and how a later render replaces
an earlier one (opennerf_core/rendered_cloud.py, Engine)."""

import dataclasses

import numpy as np

from opennerf_core.rendered_cloud import RenderedCloud
from opennerf_core.surface import SurfaceCloud


class Renders:
    """A fake field: keyframe ``index`` renders 50 points around (index, 0, 0) that move closer to it with each
    render (a field that improves), into a real cloud."""

    def __init__(self) -> None:
        self.cloud = SurfaceCloud()
        self.log: list[tuple[int, int]] = []  # (index, render number of that keyframe)
        self.stored = set(range(100))

    def render(self, index):
        if index not in self.stored:
            return None
        n = sum(1 for i, _ in self.log if i == index)
        self.log.append((index, n))
        rng = np.random.default_rng(index)
        pts = np.array([index, 0.0, 0.0]) + rng.normal(0, 0.3 / (1 + n), (50, 3))
        return pts, np.full((50, 3), 10 * n, np.uint8), np.zeros(3)

    def add(self, points, colors, origin=None):
        self.cloud.add(points, colors, 0.01)

    def remove(self, points, colors):
        self.cloud.remove(points, colors)

    def run(self, rc: RenderedCloud, steps: range) -> list[int]:
        return [s for s in steps if rc.step(s, self.render, self.add, self.remove)]


def test_keyframes_are_rendered_after_they_joined_and_again_later_replacing_the_first_render():
    r, rc = Renders(), RenderedCloud(after_steps=5, refresh_steps=20)
    rc.join(0, step=0)
    rc.join(1, step=0)
    assert r.run(rc, range(0, 5)) == []  # not before 5 steps of training on them
    assert r.run(rc, range(5, 7)) == [5, 6] and r.log == [(0, 0), (1, 0)]  # one per step
    rc.join(2, step=30)  # late: waits 5 steps of its own
    assert r.run(rc, range(7, 20)) == []
    assert r.run(rc, range(20, 30)) == [20, 21] and r.log[2:] == [(0, 1), (1, 1)]
    assert r.run(rc, range(30, 35)) == []
    assert r.run(rc, range(35, 100)) == [35, 50]
    assert len(rc) == 0 and rc.renders == 6 and rc.held_bytes() == 0
    pts, cols = r.cloud.arrays()
    # Only the last render of each keyframe is in the cloud: 150 points in 150 voxels of 1 cm, colour 10.
    assert len(pts) == 150 and np.all(cols == 10)


def test_first_renders_come_before_refreshes_and_finish_renders_what_is_left():
    r, rc = Renders(), RenderedCloud(after_steps=2, refresh_steps=4)
    for i in range(4):
        rc.join(i, step=0)
    assert r.run(rc, range(0, 5)) == [2, 3, 4]  # keyframes 0, 1, 2; then 3 before the refresh of 0
    assert r.log == [(0, 0), (1, 0), (2, 0)]
    assert r.run(rc, range(5, 6)) == [5] and r.log[-1] == (3, 0)
    held = rc.held_bytes()
    assert held == 4 * 50 * (12 + 3)
    assert rc.finish(r.render, r.add, r.remove) == 4 and len(rc) == 0 and rc.held_bytes() == 0
    assert sorted(r.log[4:]) == [(0, 1), (1, 1), (2, 1), (3, 1)]
    assert len(r.cloud) == 200 and np.all(r.cloud.arrays()[1] == 10)


def test_a_keyframe_that_left_is_not_rendered_again_and_its_points_stay():
    r, rc = Renders(), RenderedCloud(after_steps=1, refresh_steps=3)
    rc.join(7, step=0)
    rc.join(8, step=0)
    r.run(rc, range(0, 3))
    rc.forget(7)
    r.stored.discard(8)  # removed without forget: the render finds it gone
    assert r.run(rc, range(3, 10)) == []
    assert len(rc) == 0 and rc.held_bytes() == 0 and len(r.cloud) == 100
    once = RenderedCloud(after_steps=3, refresh_steps=0)  # refresh at most after_steps: one render
    once.join(1, step=0)
    assert r.run(once, range(0, 10)) == [3] and len(once) == 0


def test_the_engine_renders_keyframes_without_depth_into_the_cloud_and_replaces_their_first_surface(small_scene):
    from opennerf_core.engine import Engine
    from tests.conftest import make_fast_backend
    from tests.test_engine import engine_config

    frames, labels = small_scene
    engine = Engine(engine_config(triangulate=False, rendered_cloud_after_steps=20, rendered_cloud_refresh_steps=40),
                    backend=make_fast_backend(labels))
    engine.set_labels(labels)
    for f in frames[1:3]:
        engine.add_keyframe(dataclasses.replace(f, depth=None))
    engine.train(19)
    assert engine.rendered.renders == 0 and len(engine.cloud) == 0
    engine.train(2)  # steps 20 and 21: both keyframes' first renders
    assert engine.rendered.renders == 2 and len(engine.cloud) > 0 and engine.rendered.held_bytes() > 0
    engine.add_keyframe(dataclasses.replace(frames[3], depth=None))  # joins at step 21: first render at 41
    engine.train(19)  # step 40: the first keyframe's second and last render
    assert engine.rendered.renders == 3 and frames[1].index not in engine.rendered._in_cloud
    engine.train(1)  # step 41: the new keyframe's first render before the second's refresh (due at 40)
    assert engine.rendered.renders == 4 and frames[3].index in engine.rendered._in_cloud
    assert frames[2].index in engine.rendered._in_cloud
    engine.remove_keyframe(1)  # the second keyframe leaves: not rendered again, its points stay
    assert frames[2].index not in engine.rendered._in_cloud
    engine.train(20)  # step 61: the new keyframe's refresh
    assert engine.rendered.renders == 5 and len(engine.rendered) == 0 and not engine.rendered._in_cloud
    # Each stored keyframe's last rendered depth is kept (it votes on its neighbours' points), the one that left not.
    assert set(engine.rendered.views) == {frames[1].index, frames[3].index}
    assert engine.rendered.held_bytes() == sum(v[2].nbytes for v in engine.rendered.views.values()) > 0
    K, c2w, z = engine.rendered.views[frames[3].index]
    assert z.dtype == np.float16 and z.shape == (-(-engine.store.keyframes[1].frame.height // 2),
                                                 -(-engine.store.keyframes[1].frame.width // 2))
    engine.finish_cloud()
    assert engine.rendered.renders == 5 and len(engine.cloud) > 0
    # A render's depth view holds its points: each projects at its grid pixel with its depth.
    from opennerf_core.rendered_cloud import render_surface
    from opennerf_core.surface import project_to_pixels

    r = render_surface(engine.model, engine.store.keyframes[1].frame, 2, 64, 0)
    u, v, z, _ = project_to_pixels(r.points, *r.view[:2])
    np.testing.assert_allclose(r.view[2][v, u], z, rtol=2e-3)
    assert np.isfinite(r.view[2]).sum() == len(r.points)


def test_points_that_other_views_see_through_are_floaters_and_occluded_ones_are_kept():
    from opennerf_core.rendered_cloud import neighbour_views, seen_through
    from opennerf_core.types import Frame

    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])

    def camera(x):  # looking along +z from (x, 0, 0)
        c2w = np.eye(4)
        c2w[0, 3] = x
        return c2w

    wall = np.full((101, 101), 2.0, np.float32)  # every view measured a wall at z = 2
    wall[:, :10] = np.nan  # some pixels without a target
    views = [(K, camera(x), wall) for x in (-0.3, 0.3)]
    on_wall = np.array([[0.0, 0.0, 2.0], [0.1, -0.2, 2.05]])
    floater = np.array([[0.0, 0.0, 1.0]])  # both views see the wall behind it
    hidden = np.array([[0.0, 0.0, 3.0]])  # behind the wall: no view can tell
    got = seen_through(np.concatenate([on_wall, floater, hidden]), views)
    np.testing.assert_array_equal(got, [False, False, True, False])
    unknown = [(K, camera(-0.3), np.full_like(wall, np.nan)), (K, camera(0.3), wall)]  # the first has no target
    assert seen_through(floater, unknown)[0]  # the second alone decides
    one_each = [(K, camera(-0.3), wall), (K, camera(0.3), np.full_like(wall, 1.0))]  # one sees it, one through it
    assert not seen_through(floater, one_each)[0]

    frames = [Frame(rgb=np.zeros((101, 101, 3), np.uint8), depth=None, K=K, pose_c2w=camera(x), stamp_ns=0,
                    index=i) for i, x in enumerate((0.0, 5.0, 0.2, -0.1))]
    import torch

    depth = torch.arange(4, dtype=torch.float32)[:, None, None].expand(4, 101, 101)
    near = neighbour_views(frames, depth, 0, count=2)
    assert [float(d[0, 0]) for _, _, d in near] == [3.0, 2.0]  # nearest first, not itself, not the far one
