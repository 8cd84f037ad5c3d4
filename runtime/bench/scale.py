"""Retrieval at map scale: exact NumPy search against FAISS flat / IVF / HNSW on synthetic descriptors.

Synthetic descriptors of the real dimension with the structure of a real map: keyframes along a
walk (neighbours alike, a jump to a new place now and then), one latent walk shared by the RGB and
depth branches, each projected to its own descriptor space with its own noise; queries are noisy
views of random keyframes. Recall@k is measured against the exact Net-AF search.
"""
from __future__ import annotations

import gc
import resource
import time

import numpy as np

from ..core.log import emitter
from ..retrieval.fusion import fused_distances, topk
from ..retrieval.index import FusedIndex, have_faiss

LATENT = 48


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _dims(dim) -> tuple[int, int]:
    """(rgb, depth) descriptor sizes from one size for both or a pair."""
    d = (int(dim), int(dim)) if np.ndim(dim) == 0 else tuple(int(x) for x in dim)
    if len(d) != 2 or min(d) < 1:
        raise ValueError(f"descriptor sizes must be one size or an (rgb, depth) pair, got {dim!r}")
    return d


def synthetic_descriptors(n: int, dim, seed: int = 0, chunk: int = 65536,
                          dtype=np.float32) -> tuple[np.ndarray, np.ndarray, dict]:
    """(n, dim) RGB and depth descriptor matrices, L2-normalised, and the generator's state for queries.
    ``dim``: one size for both branches or an (rgb, depth) pair (the hybrid pair's is (4096, 768))."""
    dims = dict(zip(("rgb", "depth"), _dims(dim)))
    rng = np.random.default_rng(seed)
    steps = rng.normal(0, 0.15, (n, LATENT))
    jumps = rng.random(n) < 1.0 / 500
    steps[jumps] = rng.normal(0, 3.0, (int(jumps.sum()), LATENT))
    z = np.cumsum(steps, axis=0)
    z -= z.mean(0)
    W = {b: rng.normal(0, 1.0 / np.sqrt(LATENT), (LATENT, d)) for b, d in dims.items()}
    out = {b: np.empty((n, dims[b]), dtype) for b in W}
    for b in W:
        for lo in range(0, n, chunk):
            hi = min(n, lo + chunk)
            x = np.tanh(z[lo:hi] @ W[b]) + rng.normal(0, 0.3, (hi - lo, dims[b]))
            out[b][lo:hi] = _unit(x)
    return out["rgb"], out["depth"], {"z": z, "W": W, "seed": seed}


def synthetic_queries(state: dict, n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    src = rng.integers(0, len(state["z"]), n)
    zq = state["z"][src] + rng.normal(0, 0.1, (n, LATENT))
    q = {}
    for b, W in state["W"].items():
        q[b] = _unit(np.tanh(zq @ W) + rng.normal(0, 0.3, (n, W.shape[1]))).astype(np.float32)
    return q["rgb"], q["depth"], src


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# Maps whose float32 descriptors would exceed this are generated in float16 (half the memory; the
# exact search and the FAISS backends read them in float32 chunks): 1M x (4096 + 768) is 19.5 GB.
FLOAT16_ABOVE_BYTES = 6 << 30


def bench_scale(sizes=(1000, 10_000, 100_000, 1_000_000), dim=512, queries: int = 100, k: int = 5,
                alpha: float = 0.5, backends=("numpy", "faiss-flat", "faiss-ivf", "faiss-hnsw"),
                hnsw_max: int = 1_000_000, seed: int = 0, threads: int | None = None, log=None,
                ivf_settings=None) -> list[dict]:
    """One row per (size, backend): build s, query ms median/p90 (one query at a time), memory, recall@k.
    ``dim``: one descriptor size for both branches or an (rgb, depth) pair. ``ivf_settings``: (lists
    probed, candidates re-ranked) pairs, one row each for the IVF backends (None: their defaults)."""
    log = emitter(log, "bench")
    rows = []
    dims = _dims(dim)
    for n in sizes:
        t0 = time.perf_counter()
        store = np.float16 if 4 * n * sum(dims) > FLOAT16_ABOVE_BYTES else np.float32
        M_rgb, M_dep, state = synthetic_descriptors(n, dims, seed, dtype=store)
        gen_s = time.perf_counter() - t0
        q_rgb, q_dep, _ = synthetic_queries(state, queries, seed + 1)
        # the exact answer, all queries against one chunk of the map at a time to bound memory
        exact = [set(x.tolist()) for x in _exact_topk(q_rgb, q_dep, M_rgb, M_dep, alpha, k)]
        log(f"n={n}: descriptors {gen_s:.1f} s, {(M_rgb.nbytes + M_dep.nbytes) / 2**20:.0f} MiB "
            f"({np.dtype(store).name})")
        for backend in backends:
            if backend.startswith("faiss") and not have_faiss():
                continue
            if backend == "faiss-hnsw" and n > hnsw_max:
                continue
            if backend in ("numpy", "faiss-flat", "faiss-ivf", "faiss-hnsw") and store != np.float32:
                continue        # each keeps a float32 copy of every descriptor: more than this machine has
            gc.collect()
            t0 = time.perf_counter()
            index = FusedIndex(M_rgb, M_dep, backend=backend, seed=seed, threads=threads)
            build = time.perf_counter() - t0
            # the IVF backends once per (probed lists, re-ranked candidates) setting, on the same index
            sweep = ivf_settings if backend in ("faiss-ivf", "faiss-ivfpq") and ivf_settings else [(None, None)]
            for nprobe, rerank in sweep:
                if nprobe is not None:
                    index.set_search(nprobe=nprobe, rerank=rerank)
                times, hits = [], 0
                for i in range(queries):
                    t1 = time.perf_counter()
                    _, idx = index.search(q_rgb[i], q_dep[i], alpha, k)
                    times.append(1000 * (time.perf_counter() - t1))
                    hits += len(exact[i] & set(idx.tolist()))
                row = {"keyframes": n, "dim": dims[0] if dims[0] == dims[1] else f"{dims[0]}+{dims[1]}",
                       "backend": backend, "build_s": round(build, 2),
                       "query_ms_median": round(float(np.median(times)), 3),
                       "query_ms_p90": round(float(np.percentile(times, 90)), 3),
                       "index_mib": round(index.nbytes() / 2**20, 1),
                       f"recall@{k}": round(hits / (k * queries), 4), "peak_rss_mib": round(peak_rss_mb(), 0)}
                if nprobe is not None:
                    row["nprobe"], row["rerank"] = index.nprobe, index.rerank
                rows.append(row)
                log("  " + "  ".join(f"{a}={b}" for a, b in row.items()))
            del index
        del M_rgb, M_dep, state
        gc.collect()
    return rows


def _exact_topk(q_rgb, q_dep, M_rgb, M_dep, alpha, k, chunk=32768) -> np.ndarray:
    """(Q, k) exact top-k keyframes of each query, the map read in float32 chunks."""
    q_rgb, q_dep = np.atleast_2d(q_rgb), np.atleast_2d(q_dep)
    best_d = np.zeros((len(q_rgb), 0), np.float32)
    best_i = np.zeros((len(q_rgb), 0), np.int64)
    for lo in range(0, len(M_rgb), chunk):
        r = np.asarray(M_rgb[lo:lo + chunk], np.float32)
        d = np.asarray(M_dep[lo:lo + chunk], np.float32)
        dist = fused_distances(q_rgb, q_dep, r, d, np.full(len(q_rgb), alpha, np.float32))
        o = topk(dist, k)
        best_d = np.concatenate([best_d, np.take_along_axis(dist, o, axis=1)], axis=1)
        best_i = np.concatenate([best_i, o + lo], axis=1)
    return np.take_along_axis(best_i, topk(best_d, k), axis=1)
