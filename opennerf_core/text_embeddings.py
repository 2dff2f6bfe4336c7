"""Text embeddings for queries: a bounded LRU over the backend's text encoder, shared by parallel queries, and the
found vocabulary a query must beat (:mod:`opennerf_core.vocabulary`)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np

from opennerf_core.vocabulary import FOUND_VOCABULARY


class TextEmbeddings:
    """``embed(text)``: [D] float32, cached (the ``size`` most recently asked texts); ``vocabulary(text)``: the found
    vocabulary's embeddings and which of its names stand for the text. Thread-safe: a text asked by several threads
    at once is encoded once, and the encoder runs for one text at a time (encoders need not be thread-safe)."""

    def __init__(self, encoder: Callable[[], Any], size: int = 1024) -> None:
        self._encoder = encoder  # () -> the text encoder (the backend is made lazily)
        self.size = int(size)
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()  # guards the cache
        self._encode_lock = threading.Lock()
        self._vocab: np.ndarray | None = None
        self._vocab_nearest: np.ndarray | None = None

    def cached_texts(self) -> list[str]:
        """The cached texts, least recently asked first."""
        with self._lock:
            return list(self._cache)

    def clear(self) -> None:
        with self._lock:
            self._cache.clear()

    def embed(self, text: str) -> np.ndarray:
        with self._lock:
            hit = self._cache.get(text)
            if hit is not None:
                self._cache.move_to_end(text)
                return hit
        with self._encode_lock:
            with self._lock:
                hit = self._cache.get(text)  # encoded by another thread while this one waited
            if hit is None:
                hit = np.asarray(self._encoder().encode_text([text])[0], dtype=np.float32)
        with self._lock:
            self._cache[text] = hit
            self._cache.move_to_end(text)
            while len(self._cache) > self.size:
                self._cache.popitem(last=False)
        return hit

    def vocabulary(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        """The found vocabulary's embeddings [V, D] (computed once) and which names stand for ``text`` itself [V]:
        the name equal to it and its synonym, the vocabulary name nearest to it when it is also that name's nearest
        text ("doughnut" and "donut": a query must not lose to its own synonym). Both tests are ranks, so they
        hold in any embedding space."""
        if self._vocab is None:
            vocab = np.stack([self.embed(n) for n in FOUND_VOCABULARY])
            sims = vocab @ vocab.T
            np.fill_diagonal(sims, -np.inf)
            self._vocab_nearest = sims.max(axis=1)  # [V] each name's similarity to its nearest other name
            self._vocab = vocab
        key = text.strip().lower()
        same = np.array([n == key for n in FOUND_VOCABULARY])
        to_query = self._vocab @ self.embed(text)
        j = int(np.argmax(np.where(same, -np.inf, to_query)))
        if to_query[j] > self._vocab_nearest[j]:
            same[j] = True
        return self._vocab, same


__all__ = ["TextEmbeddings"]
