"""Convert checkpoints of the foundation models to the ONNX files of a models directory (needs torch).

``export_clip`` (this package's :mod:`.clip`), ``export_sam`` (:mod:`.sam`) and the detector exporter
(:mod:`.proposer`) each write their files; ``opennerf models export`` records them in ``manifest.json``
(:mod:`opennerf_core.backends.manifest`). Importing this package is cheap: torch loads inside the functions.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "export_clip": "opennerf_core.export.clip",
    "build_clip_model": "opennerf_core.export.clip",
    "export_sam": "opennerf_core.export.sam",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
