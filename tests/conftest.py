"""Shared fixtures: a small generated scene, a fast deterministic text encoder, tiny fields and a small demo bag.

Unit tests use :class:`HashTextEncoder` (no model load, a few microseconds per text) so that each file runs in
seconds; only the end-to-end replay goes through the real all-MiniLM-L6-v2 encoder.
"""

from __future__ import annotations

import os
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from opennerf_core.backends.base import Backend2D, TextEncoder
from opennerf_core.types import Frame, SceneLabels

REPO = Path(__file__).resolve().parents[1]
"""The repository root (where ``python -m ros2_opennerf.cli`` is run)."""

HASH_DIM = 32
"""Embedding width of :class:`HashTextEncoder`."""

TINY_FIELD = {"resolution": 32, "color_levels": (16, 32), "embed_levels": (16, 32)}
"""FieldConfig keyword arguments of the tiny fields the unit tests build."""


class HashTextEncoder(TextEncoder):
    """A deterministic stand-in for a sentence encoder: a unit Gaussian vector seeded by the text's CRC32.

    Distinct texts get nearly orthogonal embeddings, which is all the pipeline's contracts rely on.
    """

    name = "hash"
    embedding_dim = HASH_DIM

    def encode_text(self, texts: list[str]) -> np.ndarray:
        out = np.zeros((len(texts), HASH_DIM), np.float32)
        for i, text in enumerate(texts):
            v = np.random.default_rng(zlib.crc32(text.encode("utf-8"))).standard_normal(HASH_DIM)
            out[i] = v / np.linalg.norm(v)
        return out


def tiny_field_config(**overrides):
    from opennerf_core.field import FieldConfig

    return FieldConfig(**{**TINY_FIELD, **overrides})


def make_fast_backend(labels: SceneLabels | None = None, clean: bool = False, **overrides) -> Backend2D:
    """The simulated backend over :class:`HashTextEncoder` (``clean``: every failure knob off)."""
    from opennerf_core.backends.simulated import SimulatedConfig, make_simulated_backend

    config = SimulatedConfig.clean(**overrides) if clean else SimulatedConfig(**overrides)
    return make_simulated_backend(config, text_encoder=HashTextEncoder(), labels=labels)


@pytest.fixture(scope="module")
def torch_one_thread():
    """Run a module's tests on one torch thread, then restore the previous setting.

    Several processes share this machine's two cores: torch's intra-op threads then spin against each other and a
    tiny training step takes ~8x longer than on one thread. Scoped to the modules that ask for it
    (``pytestmark = pytest.mark.usefixtures("torch_one_thread")``) so other tests keep their threading.
    """
    import torch  # imported here: collecting this conftest must not load torch for test modules that never use it

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def small_scene() -> tuple[list[Frame], SceneLabels]:
    """16 frames, 80x60, of the procedural demo scene (with depth and ground-truth ids), and its labels.

    Session-scoped and shared: tests must not modify the frames in place.
    """
    from opennerf_core.scenes import SceneConfig, generate_frames

    frames, labels = generate_frames(SceneConfig(num_frames=16, width=80, height=60))
    frames = list(frames)
    for f in frames:
        for arr in (f.rgb, f.depth, f.gt_objects, f.gt_parts):
            arr.setflags(write=False)
    return frames, labels


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``python -m ros2_opennerf.cli ARGS`` in a subprocess (text output captured)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    # Nothing here starts ROS, but keep any accidental discovery on this host.
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_LOCALHOST_ONLY", "1")
    env.setdefault("OMP_NUM_THREADS", "1")  # see torch_one_thread
    return subprocess.run(
        [sys.executable, "-m", "ros2_opennerf.cli", *args],
        cwd=str(cwd or REPO), env=env, capture_output=True, text=True, timeout=timeout,
    )


@pytest.fixture(scope="session")
def demo_bag(tmp_path_factory) -> Path:
    """A 24-frame 120x90 demo bag written by ``make-scene`` (the real command, in a subprocess)."""
    path = tmp_path_factory.mktemp("demo_bag") / "scene.mcap"
    proc = run_cli("make-scene", str(path), "--frames", "24", "--size", "120x90", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert path.is_file()
    return path
