"""Descriptor matching: mutual nearest neighbours with Lowe's ratio test, vectorised NumPy.

Float descriptors (unit L2) are compared by one matrix product (squared distance = 2 - 2 cos);
binary descriptors (uint8 packed bits) by Hamming distance: ``distance_matrix`` as one matrix product
of the unpacked bits (``popcount(a xor b) = |a| + |b| - 2 a.b``), the matcher through OpenCV's
brute-force Hamming matcher (popcount; 15x faster than the NumPy product at 2048 x 2048).
"""
from __future__ import annotations

import cv2
import numpy as np

from ..features.base import Features

_EMPTY = np.zeros((0, 2), dtype=np.int64)


def distance_matrix(dq: np.ndarray, dk: np.ndarray) -> np.ndarray:
    """(Nq, Nk) descriptor distances: Euclidean for unit float vectors, Hamming bits for uint8."""
    if dq.dtype == np.uint8 or dk.dtype == np.uint8:
        if dq.dtype != dk.dtype or dq.shape[1] != dk.shape[1]:
            raise ValueError("cannot match binary descriptors against float ones or of another size")
        bq = np.unpackbits(dq, axis=1).astype(np.float32)
        bk = np.unpackbits(dk, axis=1).astype(np.float32)
        return bq.sum(1)[:, None] + bk.sum(1)[None, :] - 2.0 * (bq @ bk.T)
    if dq.shape[1] != dk.shape[1]:
        raise ValueError(f"descriptor sizes differ: {dq.shape[1]} vs {dk.shape[1]}")
    sim = dq.astype(np.float32, copy=False) @ dk.astype(np.float32, copy=False).T
    return np.sqrt(np.maximum(2.0 - 2.0 * sim, 0.0))


_BLOCK = 256   # query rows per block of similarities: cache-sized blocks beat one whole product (BENCHMARKS.md, "Code choices")


def _best_two(dq: np.ndarray, dkT: np.ndarray):
    """For unit rows dq (n, D) against dkT (D, m): each row's best column, best and second-best
    similarity (-1 when m == 1), and each column's best similarity over these rows."""
    n, m = len(dq), dkT.shape[1]
    nn = np.empty(n, np.int64)
    s1 = np.empty(n, np.float32)
    s2 = np.full(n, -1.0, np.float32)
    col = np.full(m, -np.inf, np.float32)
    for a in range(0, n, _BLOCK):
        S = dq[a:a + _BLOCK] @ dkT
        r = np.arange(len(S))
        j = S.argmax(axis=1)
        nn[a:a + _BLOCK] = j
        s1[a:a + _BLOCK] = S[r, j]
        np.maximum(col, S.max(axis=0), out=col)
        if m > 1:
            S[r, j] = -np.inf
            s2[a:a + _BLOCK] = S.max(axis=1)
    return nn, s1, s2, col


def match_descriptors(dq: np.ndarray, dk: np.ndarray, ratio: float = 0.9,
                      max_distance: float | None = None, executor=None) -> np.ndarray:
    """(M, 2) index pairs (query, keyframe): mutual nearest neighbours passing the ratio test.

    A pair (i, j) is kept when j is i's nearest neighbour, i is j's nearest neighbour, and the
    distance to j is below ``ratio`` times the distance to i's second-nearest neighbour (with a
    single keyframe descriptor there is no second neighbour and the test passes). ``ratio >= 1``
    turns the ratio test off; ``max_distance`` optionally bounds the distance itself. ``executor``
    (a ``concurrent.futures`` executor with a free worker) takes half the float rows.
    """
    nq, nk = len(dq), len(dk)
    if nq == 0 or nk == 0:
        return _EMPTY.copy()
    rows = np.arange(nq)
    if dq.dtype == np.uint8 or dk.dtype == np.uint8:
        # Hamming distances through OpenCV's brute-force matcher (popcount), two nearest per query
        # and the nearest query of each keyframe descriptor: the same test as the float path.
        if dq.dtype != dk.dtype or dq.shape[1] != dk.shape[1]:
            raise ValueError("cannot match binary descriptors against float ones or of another size")
        bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        k = 2 if nk > 1 else 1
        knn = bf.knnMatch(np.ascontiguousarray(dq), np.ascontiguousarray(dk), k=k)
        nn = np.array([m[0].trainIdx for m in knn], np.int64)
        d1 = np.array([m[0].distance for m in knn], np.float64)
        d2 = np.array([m[1].distance if len(m) > 1 else np.inf for m in knn], np.float64)
        back = bf.match(np.ascontiguousarray(dk), np.ascontiguousarray(dq))
        col_min = np.full(nk, np.inf)
        col_min[[m.queryIdx for m in back]] = [m.distance for m in back]
        mutual = d1 <= col_min[nn]
    else:
        if dq.shape[1] != dk.shape[1]:
            raise ValueError(f"descriptor sizes differ: {dq.shape[1]} vs {dk.shape[1]}")
        # Unit vectors: work on the similarity matrix, distances only for two per row. The rows go
        # in blocks (a block's similarities stay in cache), half of them in ``executor``'s thread
        # when one is given: NumPy's product and reductions release the GIL.
        dq = dq.astype(np.float32, copy=False)
        dkT = np.ascontiguousarray(dk.astype(np.float32, copy=False).T)
        if executor is not None and nq >= 2 * _BLOCK:
            half = nq // 2
            other = executor.submit(_best_two, dq[half:], dkT)
            a = _best_two(dq[:half], dkT)
            b = other.result()
            nn, s1, s2 = (np.concatenate([x, y]) for x, y in zip(a[:3], b[:3]))
            col = np.maximum(a[3], b[3])
        else:
            nn, s1, s2, col = _best_two(dq, dkT)
        mutual = s1 >= col[nn]
        d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
        d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0)) if nk > 1 else np.full(nq, np.inf)
    keep = mutual
    if ratio < 1.0:
        keep = keep & (d1 < ratio * d2)
    if max_distance is not None:
        keep = keep & (d1 <= max_distance)
    qi = rows[keep]
    return np.stack([qi, nn[keep]], axis=1).astype(np.int64)


def match_mutual(fq: Features, fk: Features, ratio: float = 0.9,
                 max_distance: float | None = None, executor=None) -> np.ndarray:
    """Mutual nearest-neighbour + ratio-test matches between two ``Features`` (see match_descriptors)."""
    return match_descriptors(fq.descriptors, fk.descriptors, ratio=ratio, max_distance=max_distance,
                             executor=executor)
