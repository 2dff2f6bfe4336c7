"""Aligning mask proposals across views with a tracker's per-pixel ids (the paper's majority vote, Sec. 3.3).

The tracker's own segmentation is unreliable across frames, so a proposal mask does not use it directly: it takes the
id that is most frequent among its pixels.
"""

from __future__ import annotations

import numpy as np

UNTRACKED = 0
"""Track id meaning "no track" in id images and in vote results."""


def majority_vote_ids(masks: np.ndarray, id_image: np.ndarray, min_fraction: float = 0.1) -> np.ndarray:
    """Track id of each mask: the most frequent non-zero id among its pixels.

    Args:
        masks: ``[K, H, W]`` bool proposal masks.
        id_image: ``[H, W]`` integer track ids, 0 = untracked.
        min_fraction: a mask whose tracked (non-zero) pixels are fewer than this fraction of its area gets 0,
            so a mask lying mostly on untracked pixels is not attached to a track by a few stray pixels.

    Returns:
        ``[K] int64`` ids; 0 for empty masks and masks below ``min_fraction``. Ties go to the smaller id.
    """
    masks = np.asarray(masks)
    id_image = np.asarray(id_image)
    if masks.ndim != 3:
        raise ValueError(f"majority_vote_ids: masks must be [K, H, W], got shape {masks.shape}")
    if id_image.ndim != 2 or id_image.shape != masks.shape[1:]:
        raise ValueError(f"majority_vote_ids: id_image must be [H, W] = {masks.shape[1:]}, got shape {id_image.shape}")
    if not np.issubdtype(id_image.dtype, np.integer):
        raise ValueError(f"majority_vote_ids: id_image must hold integers, got dtype {id_image.dtype}")
    k = masks.shape[0]
    if k == 0:
        return np.zeros(0, np.int64)
    # Compact the ids so the (mask, id) histogram is [K, U] with U = number of distinct ids in the image.
    uniq, labels = np.unique(id_image.reshape(-1), return_inverse=True)  # [U], [H*W]
    u = uniq.size
    mask_idx, pix = np.nonzero(masks.reshape(k, -1).astype(bool, copy=False))
    counts = np.bincount(mask_idx * u + labels[pix], minlength=k * u).reshape(k, u)  # [K, U]
    area = counts.sum(axis=1)  # [K]
    untracked = uniq == UNTRACKED
    tracked_area = area - counts[:, untracked].sum(axis=1)
    counts[:, untracked] = -1  # never the winner
    # argmax returns the first maximum and uniq is sorted, so ties go to the smaller id.
    winner = uniq[np.argmax(counts, axis=1)].astype(np.int64)  # [K]
    ok = (tracked_area > 0) & (tracked_area >= min_fraction * area)
    return np.where(ok, winner, UNTRACKED).astype(np.int64)
