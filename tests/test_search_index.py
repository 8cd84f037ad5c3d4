"""Keyframe search: the FAISS backends agree with the exact Net-AF search on structured descriptors."""
import numpy as np
import pytest

from rgbd_reloc.runtime.bench_scale import synthetic_descriptors, synthetic_queries
from rgbd_reloc.runtime.retrieval import fused_distances, topk
from rgbd_reloc.runtime.search_index import FAISS_MIN_KEYFRAMES, FusedIndex, have_faiss


@pytest.fixture(scope="module")
def data():
    M_rgb, M_dep, state = synthetic_descriptors(20_000, 256, seed=3)
    q_rgb, q_dep, src = synthetic_queries(state, 40, seed=4)
    return M_rgb, M_dep, q_rgb, q_dep, src


def test_numpy_backend_is_the_exact_fused_search(data):
    M_rgb, M_dep, q_rgb, q_dep, src = data
    index = FusedIndex(M_rgb, M_dep, backend="numpy")
    alphas = np.linspace(0, 1, len(q_rgb)).astype(np.float32)   # a different alpha per query
    dist, idx = index.search(q_rgb, q_dep, alphas, k=5)
    ref = fused_distances(q_rgb, q_dep, M_rgb, M_dep, alphas)
    assert np.array_equal(idx, topk(ref, 5))
    assert np.allclose(dist, np.take_along_axis(ref, idx, 1), atol=1e-6)
    # the synthetic queries are views of known keyframes: the source is almost always ranked near the top
    hit = np.mean([np.any(np.abs(r - s) <= 3) for s, r in zip(src, idx)])
    assert hit > 0.8
    d1, i1 = index.search(q_rgb[0], q_dep[0], 0.5, k=3)
    assert i1.shape == (3,) and np.all(np.diff(d1) >= 0)


@pytest.mark.parametrize("backend", ["faiss-flat", "faiss-ivf", "faiss-hnsw"])
def test_faiss_backends_recall_against_exact(data, backend):
    if not have_faiss():
        pytest.fail("faiss-cpu is part of the dev install (extra 'faiss'); it is missing")
    M_rgb, M_dep, q_rgb, q_dep, _ = data
    exact = FusedIndex(M_rgb, M_dep, backend="numpy")
    approx = FusedIndex(M_rgb, M_dep, backend=backend, seed=0)
    for alpha in (0.0, 0.5, 1.0):
        _, ie = exact.search(q_rgb, q_dep, alpha, k=5)
        _, ia = approx.search(q_rgb, q_dep, alpha, k=5)
        recall = np.mean([len(set(a) & set(e)) / 5 for a, e in zip(ia, ie)])
        assert recall >= (0.999 if backend == "faiss-flat" else 0.95), (backend, alpha, recall)


def test_auto_backend_switches_above_the_stated_size(data):
    M_rgb, M_dep, *_ = data
    assert FusedIndex(M_rgb[:5000], M_dep[:5000]).backend == "numpy"
    big = np.repeat(M_rgb[:1000], FAISS_MIN_KEYFRAMES // 1000, axis=0)
    assert FusedIndex(big, big, nlist=16).backend == "faiss-ivf"
    with pytest.raises(ValueError, match="unknown search backend"):
        FusedIndex(M_rgb, M_dep, backend="annoy")
