"""Import packages that want torchvision (open_clip, segment_anything) where no working torchvision exists.

Why: open_clip and segment_anything import torchvision at module top, but only for preprocessing transforms, NMS in
automatic mask generation and a frozen batch norm: none of which the ONNX export uses (preprocessing is done in
numpy at run time). PyPI's torchvision wheel for torch 2.13 links CUDA libraries that the CPU torch build lacks, so it
fails at import, and installing it would also break ``transformers`` (sentence-transformers, the MiniLM backend),
which imports torchvision whenever it is installed. So torchvision is *not* a requirement: while the exporter
imports open_clip, :func:`torchvision_available_or_stubbed` serves a placeholder ``torchvision`` package whose
attributes are inert classes that raise on use, then removes it from ``sys.modules`` again, so that nothing else in
the process (torch.onnx included) sees a fake torchvision. A working torchvision, where one is installed, is used
as it is.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import types
from collections.abc import Iterator

_ROOT = "torchvision"


class _PlaceholderMeta(type):
    """Any attribute of a placeholder class is another placeholder (``InterpolationMode.BICUBIC`` at import time)."""

    def __getattr__(cls, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return _placeholder(f"{cls.__qualname__}.{name}")


def _placeholder(qualname: str) -> type:
    def _refuse(self, *args, **kwargs):
        raise RuntimeError(
            f"{qualname} needs a working torchvision; this process runs with opennerf's torchvision placeholder "
            "(export only: preprocessing is done in numpy at run time)"
        )

    return _PlaceholderMeta(qualname.rsplit(".", 1)[-1], (), {"__init__": _refuse, "__qualname__": qualname})


class _StubModule(types.ModuleType):
    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        value = _placeholder(f"{self.__name__}.{name}")
        setattr(self, name, value)
        return value


class _StubLoader(importlib.abc.Loader):
    def create_module(self, spec):
        module = _StubModule(spec.name)
        module.__path__ = []  # every name is a package, so ``torchvision.ops.misc`` imports
        return module

    def exec_module(self, module) -> None:
        return None


class _StubFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        if fullname == _ROOT or fullname.startswith(_ROOT + "."):
            return importlib.machinery.ModuleSpec(fullname, _StubLoader(), is_package=True)
        return None


def _drop_modules(prefix: str) -> None:
    for name in [n for n in sys.modules if n == prefix or n.startswith(prefix + ".")]:
        del sys.modules[name]


def real_torchvision_works() -> bool:
    """True when ``import torchvision`` succeeds (tried once per process; a failed try leaves no modules behind)."""
    if isinstance(sys.modules.get(_ROOT), _StubModule):
        return False
    if _ROOT in sys.modules:
        return True
    if importlib.util.find_spec(_ROOT) is None:
        return False
    try:
        importlib.import_module(_ROOT)
    except Exception:  # the CUDA-linked wheel raises RuntimeError/OSError, not ImportError
        _drop_modules(_ROOT)
        return False
    return True


@contextlib.contextmanager
def torchvision_available_or_stubbed() -> Iterator[bool]:
    """Within the block ``import torchvision`` works; yields True when it is the real one.

    Import the packages that need it inside the block; they keep the placeholders they bound.
    """
    if real_torchvision_works():
        yield True
        return
    finder = _StubFinder()
    sys.meta_path.insert(0, finder)
    try:
        yield False
    finally:
        sys.meta_path.remove(finder)
        _drop_modules(_ROOT)
        _forget_cached_availability()


def _forget_cached_availability() -> None:
    """transformers caches "is torchvision installed?" (a find_spec probe) the first time it asks; if it asked
    while the placeholder was served (open_clip imports transformers for its HF text towers), it would later import
    torchvision for real and fail. Clearing its caches makes it ask again, now that there is no placeholder."""
    utils = sys.modules.get("transformers.utils.import_utils")
    if utils is None:
        return
    for value in list(vars(utils).values()):
        clear = getattr(value, "cache_clear", None)
        if callable(clear):
            clear()


def import_with_torchvision(module_name: str) -> types.ModuleType:
    """``importlib.import_module(module_name)`` with torchvision real or stubbed (see the module docstring)."""
    with torchvision_available_or_stubbed():
        return importlib.import_module(module_name)
