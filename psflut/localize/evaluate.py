"""Evaluation against ground truth: one-to-one matching of localizations."""

from __future__ import annotations

import numpy as np

__all__ = ["match_localizations"]


def match_localizations(truth_frame, truth_x, truth_y, frame, x, y, radius: float):
    """One-to-one matching of localizations to ground truth, per frame (EPFL 2016 rules:
    greedy by distance, pairs farther than ``radius`` are not matched).

    Parameters
    ----------
    truth_frame, truth_x, truth_y : (k,) arrays
    frame, x, y : (m,) arrays
        Same units as ``radius``.

    Returns
    -------
    (p, 2) int ndarray
        Index pairs (truth, localization).
    """
    pairs = []
    for f in np.unique(truth_frame):
        a = np.flatnonzero(truth_frame == f)
        b = np.flatnonzero(frame == f)
        if not b.size:
            continue
        dist = np.hypot(truth_x[a, None] - x[None, b], truth_y[a, None] - y[None, b])
        used_a, used_b = set(), set()
        for flat in np.argsort(dist, axis=None):
            i, j = divmod(int(flat), b.size)
            if dist[i, j] > radius:
                break
            if i not in used_a and j not in used_b:
                used_a.add(i)
                used_b.add(j)
                pairs.append((a[i], b[j]))
    return np.array(pairs, dtype=int).reshape(-1, 2)
