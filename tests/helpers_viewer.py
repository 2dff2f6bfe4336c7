"""Shared by the viewer, visualization and results tests: a small trained engine with held-out views, saved as a
checkpoint and loaded back (the way `opennerf view` gets it), over the fast hash text encoder."""

from __future__ import annotations

from pathlib import Path

from conftest import make_fast_backend, tiny_field_config


def small_engine(small_scene, n_frames: int = 5, steps: int = 3, fast_text: bool = True):
    """An engine trained a few steps on frames 1..n of the small scene, with frames 0 and 8 as held-out views
    (``fast_text`` False: the configured simulated backend with its real text encoder, as a node rebuilds it)."""
    from opennerf_core.engine import Engine, EngineConfig
    from opennerf_core.evaluation import held_out_views
    from opennerf_core.training import TrainerConfig

    frames, labels = small_scene
    engine = Engine(EngineConfig(field=tiny_field_config(), trainer=TrainerConfig(rays_per_step=256), device="cpu"),
                    backend=make_fast_backend(labels) if fast_text else None)
    engine.set_labels(labels)
    for f in frames[1 : 1 + n_frames]:
        engine.add_keyframe(f)
    engine.train(steps, progress=False)
    engine.finish_cloud()
    engine.extra_views = held_out_views(engine, [frames[0], frames[8]])
    return engine


def small_checkpoint_engine(small_scene, directory: Path):
    """:func:`small_engine` saved with ``Engine.save_checkpoint`` and loaded back with ``Engine.load_checkpoint``."""
    from opennerf_core.engine import Engine

    path = Path(directory) / "checkpoint.safetensors"
    small_engine(small_scene).save_checkpoint(str(path))
    return Engine.load_checkpoint(str(path), backend=make_fast_backend(small_scene[1])), path


CANDIDATE_TEXTS = ("table", "book", "mug", "donut", "water bottle", "floor", "bowl", "apple", "toy car",
                   "soccer ball", "traffic cone", "zebra", "spaceship", "submarine", "volcano")
"""Texts to pick a found and a not-found answer from: which ones a tiny field finds depends on its few training
steps and the found rule, so tests pick them at run time instead of naming them."""


def found_and_missing(engine, count: int = 1) -> tuple[list[str], str]:
    """``count`` texts the engine finds and one it does not (AssertionError when the engine gives neither)."""
    found, missing = [], None
    for text in CANDIDATE_TEXTS:
        result = engine.query(text, render_image=False)
        if result.found and len(found) < count:
            found.append(text)
        elif not result.found and missing is None:
            missing = text
        if len(found) == count and missing is not None:
            return found, missing
    raise AssertionError(f"of {CANDIDATE_TEXTS}, found {found} and not found {missing}: expected {count} and one")
