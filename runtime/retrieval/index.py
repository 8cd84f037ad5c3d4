"""Nearest-keyframe search over the fused global descriptors, exact (NumPy) or approximate (FAISS).

The Net-AF distance ``alpha*||q_rgb - f_rgb|| + (1-alpha)*||q_depth - f_depth||`` is not one inner
product, but on L2-normalised descriptors its two terms are monotone in ``q_rgb.f_rgb`` and
``q_depth.f_depth``. The approximate backends therefore index the concatenation ``[f_rgb, f_depth]``
and search it with the query ``[alpha*q_rgb, (1-alpha)*q_depth]`` (inner product), which a
per-query alpha needs no re-indexing for; the ``rerank`` best candidates are then re-ranked with
the exact Net-AF distance. Below ``FAISS_MIN_KEYFRAMES`` keyframes the exact NumPy search is as fast
and is used; above it FAISS is used when installed (the ``faiss`` extra): IVF, or IVF-PQ (codes of
``PQ_BYTES`` per keyframe, 64 lists probed, 1024 candidates re-ranked) once float32 copies of the descriptors would
pass ``PQ_ABOVE_BYTES``; the map's own (memory-mapped, possibly float16) rows serve the re-rank.
"""
from __future__ import annotations

import numpy as np

from ..core.choices import SEARCH_BACKENDS
from ..core.errors import InputError
from .fusion import fused_distances, topk

# Where exact NumPy search grows slower than FAISS's inverted lists at the hybrid pair's size
# (`reloc-bench scale`; BENCHMARKS.md, "Retrieval at map scale"): from here on FAISS.
FAISS_MIN_KEYFRAMES = 5_000


# Above this many bytes of float32 descriptors (both branches) ``auto`` compresses the index:
# IVF-PQ codes of PQ_BYTES per keyframe instead of IVF's own float32 copy of every descriptor, which
# at 1M keyframes of the hybrid pair's 4096 + 768 dimensions would be 19.5 GB (BENCHMARKS.md).
PQ_ABOVE_BYTES = 2 << 30


PQ_BYTES = 64


def have_faiss() -> bool:
    try:
        import faiss  # noqa: F401
    except ImportError:
        return False
    return True


class FusedIndex:
    """Top-k keyframes by Net-AF distance over (N, D_rgb) and (N, D_depth) L2-normalised matrices."""

    def __init__(self, map_rgb: np.ndarray, map_depth: np.ndarray, backend: str = "auto",
                 rerank: int | None = None, nlist: int | None = None, nprobe: int | None = None, hnsw_m: int = 32,
                 ef_search: int = 128, seed: int = 0, threads: int | None = None):
        if backend not in SEARCH_BACKENDS:
            raise InputError(f"unknown search backend {backend!r}; one of {', '.join(SEARCH_BACKENDS)}")
        if len(map_rgb) != len(map_depth):
            raise ValueError("RGB and depth descriptor matrices have different numbers of keyframes")
        n = len(map_rgb)
        if backend == "auto":
            backend = "numpy"
            if n >= FAISS_MIN_KEYFRAMES and have_faiss():
                dims = np.shape(map_rgb)[1] + np.shape(map_depth)[1]
                backend = "faiss-ivfpq" if 4 * n * dims > PQ_ABOVE_BYTES else "faiss-ivf"
        # The exact backend multiplies float32 matrices; the FAISS backends keep their own copy (or
        # codes) and re-rank a few rows from these, which may then be float16 (half the memory).
        keep = np.float32 if backend == "numpy" else None
        self.map_rgb = np.ascontiguousarray(map_rgb, dtype=keep)
        self.map_depth = np.ascontiguousarray(map_depth, dtype=keep)
        self.backend = backend
        # Compressed codes rank coarser: more lists probed and more candidates re-ranked exactly;
        # the recall of each setting at 1M keyframes (reloc-bench scale --ivf-settings) is in
        # BENCHMARKS.md, "Code choices".
        pq = backend == "faiss-ivfpq"
        self.rerank = int(rerank if rerank is not None else (1024 if pq else 64))
        nprobe = int(nprobe if nprobe is not None else (64 if pq else 16))
        self._index = None
        if backend != "numpy":
            self._index = _build_faiss(self.map_rgb, self.map_depth, backend, nlist, nprobe,
                                       hnsw_m, ef_search, seed, threads)

    def __len__(self) -> int:
        return len(self.map_rgb)

    @property
    def nprobe(self) -> int | None:
        """Inverted lists probed per query (IVF backends; None otherwise)."""
        return int(self._index.nprobe) if self._index is not None and hasattr(self._index, "nprobe") else None

    def set_search(self, nprobe: int | None = None, rerank: int | None = None) -> None:
        """Change how many inverted lists a query probes (IVF backends) and how many candidates are
        re-ranked exactly, without rebuilding the index."""
        if nprobe is not None:
            if self.nprobe is None:
                raise InputError(f"backend {self.backend!r} has no inverted lists to probe")
            self._index.nprobe = int(min(int(nprobe), self._index.nlist))
        if rerank is not None:
            self.rerank = int(rerank)

    def search(self, q_rgb: np.ndarray, q_depth: np.ndarray, alpha, k: int = 5) -> tuple[np.ndarray, np.ndarray]:
        """(distances, indices) of the k nearest keyframes, nearest first; rows for a batch of queries."""
        single = np.ndim(q_rgb) == 1
        qr = np.atleast_2d(np.asarray(q_rgb, dtype=np.float32))
        qd = np.atleast_2d(np.asarray(q_depth, dtype=np.float32))
        a = np.broadcast_to(np.asarray(alpha, dtype=np.float32), (len(qr),))
        if self._index is None:
            d = fused_distances(qr, qd, self.map_rgb, self.map_depth, a)
            idx = topk(d, k)
            dist = np.take_along_axis(d, idx, axis=1)
        else:
            q = np.hstack([a[:, None] * qr, (1 - a)[:, None] * qd]).astype(np.float32)
            _, cand = self._index.search(q, max(self.rerank, k))
            dist = np.full((len(qr), k), np.inf, np.float32)
            idx = np.full((len(qr), k), -1, np.int64)
            for i in range(len(qr)):
                c = cand[i][cand[i] >= 0]
                d = fused_distances(qr[i], qd[i], self.map_rgb[c], self.map_depth[c], float(a[i]))
                o = topk(d, k)
                dist[i, :len(o)], idx[i, :len(o)] = d[o], c[o]
        return (dist[0], idx[0]) if single else (dist, idx)

    def nbytes(self) -> int:
        """Memory of the descriptors plus, for FAISS, an estimate of the index's own storage."""
        base = self.map_rgb.nbytes + self.map_depth.nbytes
        if self._index is None:
            return base
        import faiss
        return base + int(faiss.serialize_index(self._index).nbytes)


def _build_faiss(map_rgb, map_depth, backend: str, nlist, nprobe, hnsw_m, ef_search, seed, threads,
                 chunk: int = 65536):
    try:
        import faiss
    except ImportError:
        raise InputError(f"search backend {backend!r} needs FAISS: pip install 'rgbd-reloc[faiss]'") from None
    if threads:
        faiss.omp_set_num_threads(int(threads))
    n, d = len(map_rgb), map_rgb.shape[1] + map_depth.shape[1]

    def rows(lo, hi):
        return np.hstack([map_rgb[lo:hi], map_depth[lo:hi]]).astype(np.float32)
    if backend == "faiss-flat":
        index = faiss.IndexFlatIP(d)
    elif backend == "faiss-hnsw":
        index = faiss.IndexHNSWFlat(d, int(hnsw_m), faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = 80
        index.hnsw.efSearch = int(ef_search)
    else:
        # 4 sqrt(n) lists, at most 1024: k-means training and assignment stay within a minute at 1M on 2 cores.
        nlist = int(nlist or max(16, min(1024, round(4 * np.sqrt(n)))))
        quantizer = faiss.IndexFlatIP(d)
        if backend == "faiss-ivfpq":
            # PQ_BYTES sub-quantizers of 8 bits (the largest count up to it that divides d); the
            # candidates it returns are re-ranked exactly from the map's own descriptors
            m = max(c for c in range(1, PQ_BYTES + 1) if d % c == 0)
            index = faiss.IndexIVFPQ(quantizer, d, nlist, m, 8, faiss.METRIC_INNER_PRODUCT)
        else:
            index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_INNER_PRODUCT)
        rng = np.random.default_rng(seed)
        pick = np.sort(rng.choice(n, size=min(n, 40 * nlist), replace=False))
        train = np.hstack([map_rgb[pick], map_depth[pick]]).astype(np.float32)
        index.cp.seed = int(seed)
        index.train(train)
        index.nprobe = int(min(nprobe, nlist))
    for lo in range(0, n, chunk):
        index.add(rows(lo, min(n, lo + chunk)))
    return index
