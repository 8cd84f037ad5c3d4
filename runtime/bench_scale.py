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

from .retrieval import fused_distances, topk
from .search_index import FusedIndex, have_faiss

LATENT = 48


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def synthetic_descriptors(n: int, dim: int, seed: int = 0, chunk: int = 65536,
                          dtype=np.float32) -> tuple[np.ndarray, np.ndarray, dict]:
    """(n, dim) RGB and depth descriptor matrices, L2-normalised, and the generator's state for queries."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(0, 0.15, (n, LATENT))
    jumps = rng.random(n) < 1.0 / 500
    steps[jumps] = rng.normal(0, 3.0, (int(jumps.sum()), LATENT))
    z = np.cumsum(steps, axis=0)
    z -= z.mean(0)
    W = {b: rng.normal(0, 1.0 / np.sqrt(LATENT), (LATENT, dim)) for b in ("rgb", "depth")}
    out = {b: np.empty((n, dim), dtype) for b in W}
    for b in W:
        for lo in range(0, n, chunk):
            hi = min(n, lo + chunk)
            x = np.tanh(z[lo:hi] @ W[b]) + rng.normal(0, 0.3, (hi - lo, dim))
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


def bench_scale(sizes=(1000, 10_000, 100_000, 1_000_000), dim: int = 512, queries: int = 100, k: int = 5,
                alpha: float = 0.5, backends=("numpy", "faiss-flat", "faiss-ivf", "faiss-hnsw"),
                hnsw_max: int = 1_000_000, seed: int = 0, threads: int | None = None, log=print) -> list[dict]:
    """One row per (size, backend): build s, query ms median/p90 (one query at a time), memory, recall@k."""
    rows = []
    for n in sizes:
        t0 = time.perf_counter()
        M_rgb, M_dep, state = synthetic_descriptors(n, dim, seed)
        gen_s = time.perf_counter() - t0
        q_rgb, q_dep, _ = synthetic_queries(state, queries, seed + 1)
        exact = []
        for i in range(queries):  # the exact answer, in chunks of the map to bound memory
            exact.append(set(_exact_topk(q_rgb[i], q_dep[i], M_rgb, M_dep, alpha, k).tolist()))
        log(f"n={n}: descriptors {gen_s:.1f} s, {2 * M_rgb.nbytes / 2**20:.0f} MiB")
        for backend in backends:
            if backend.startswith("faiss") and not have_faiss():
                continue
            if backend == "faiss-hnsw" and n > hnsw_max:
                continue
            gc.collect()
            t0 = time.perf_counter()
            index = FusedIndex(M_rgb, M_dep, backend=backend, seed=seed, threads=threads)
            build = time.perf_counter() - t0
            times, hits = [], 0
            for i in range(queries):
                t1 = time.perf_counter()
                _, idx = index.search(q_rgb[i], q_dep[i], alpha, k)
                times.append(1000 * (time.perf_counter() - t1))
                hits += len(exact[i] & set(idx.tolist()))
            row = {"keyframes": n, "dim": dim, "backend": backend, "build_s": round(build, 2),
                   "query_ms_median": round(float(np.median(times)), 3),
                   "query_ms_p90": round(float(np.percentile(times, 90)), 3),
                   "index_mib": round(index.nbytes() / 2**20, 1),
                   f"recall@{k}": round(hits / (k * queries), 4), "peak_rss_mib": round(peak_rss_mb(), 0)}
            rows.append(row)
            log("  " + "  ".join(f"{a}={b}" for a, b in row.items()))
            del index
        del M_rgb, M_dep, state
        gc.collect()
    return rows


def _exact_topk(q_rgb, q_dep, M_rgb, M_dep, alpha, k, chunk=262144):
    best_d, best_i = np.zeros(0), np.zeros(0, np.int64)
    for lo in range(0, len(M_rgb), chunk):
        d = fused_distances(q_rgb, q_dep, M_rgb[lo:lo + chunk], M_dep[lo:lo + chunk], alpha)
        o = topk(d, k)
        best_d = np.concatenate([best_d, d[o]])
        best_i = np.concatenate([best_i, o + lo])
    return best_i[topk(best_d, k)]
