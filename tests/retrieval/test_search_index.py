"""Keyframe search: the FAISS backends agree with the exact Net-AF search on structured descriptors."""
import numpy as np
import pytest
from rgbd_reloc.runtime.bench.scale import synthetic_descriptors, synthetic_queries
from rgbd_reloc.runtime.retrieval.fusion import fused_distances, topk
from rgbd_reloc.runtime.retrieval.index import FAISS_MIN_KEYFRAMES, FusedIndex, have_faiss
from tolerances import UNIT_NORM_ATOL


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


@pytest.mark.parametrize("backend", ["faiss-flat", "faiss-ivf", "faiss-ivfpq", "faiss-hnsw"])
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
    small = FAISS_MIN_KEYFRAMES - 1
    assert FusedIndex(M_rgb[:small], M_dep[:small]).backend == "numpy"
    big = np.repeat(M_rgb[:1000], FAISS_MIN_KEYFRAMES // 1000, axis=0)
    assert FusedIndex(big, big, nlist=16).backend == "faiss-ivf"
    with pytest.raises(ValueError, match="unknown search backend"):
        FusedIndex(M_rgb, M_dep, backend="annoy")


def test_auto_backend_compresses_a_map_too_large_for_float32_copies(data, monkeypatch):
    """Above PQ_ABOVE_BYTES of descriptors the index keeps IVF-PQ codes (PQ_BYTES a keyframe), not
    float32 copies; the map's own rows, here float16, serve the exact re-rank."""
    import rgbd_reloc.runtime.retrieval.index as si
    M_rgb, M_dep, q_rgb, q_dep, _ = data
    assert FusedIndex(M_rgb, M_dep).backend == "faiss-ivf"
    monkeypatch.setattr(si, "PQ_ABOVE_BYTES", 4 * len(M_rgb) * 256)
    half = FusedIndex(M_rgb.astype(np.float16), M_dep.astype(np.float16), seed=0)
    assert half.backend == "faiss-ivfpq" and half.map_rgb.dtype == np.float16
    assert half.nbytes() < M_rgb.nbytes + M_dep.nbytes + len(M_rgb) * (si.PQ_BYTES + 64)
    _, ie = FusedIndex(M_rgb, M_dep, backend="numpy").search(q_rgb, q_dep, 0.5, k=5)
    _, ia = half.search(q_rgb, q_dep, 0.5, k=5)
    assert np.mean([len(set(a) & set(e)) / 5 for a, e in zip(ia, ie)]) >= 0.95


def test_synthetic_descriptors_take_a_size_per_branch():
    r, d, state = synthetic_descriptors(300, (96, 24), seed=1)
    assert r.shape == (300, 96) and d.shape == (300, 24)
    assert np.allclose(np.linalg.norm(r, axis=1), 1, atol=UNIT_NORM_ATOL) and np.allclose(np.linalg.norm(d, axis=1), 1, atol=UNIT_NORM_ATOL)
    qr, qd, _ = synthetic_queries(state, 5)
    assert qr.shape == (5, 96) and qd.shape == (5, 24)
    with pytest.raises(ValueError, match="descriptor sizes"):
        synthetic_descriptors(10, (1, 2, 3))


def test_search_settings_change_without_a_rebuild(data):
    M_rgb, M_dep, q_rgb, q_dep, _ = data
    if not have_faiss():
        pytest.fail("faiss-cpu is part of the dev install (extra 'faiss'); it is missing")
    pq = FusedIndex(M_rgb, M_dep, backend="faiss-ivfpq", seed=0)
    assert (pq.nprobe, pq.rerank) == (64, 1024)                    # the IVF-PQ defaults
    ivf = FusedIndex(M_rgb, M_dep, backend="faiss-ivf", seed=0)
    assert (ivf.nprobe, ivf.rerank) == (16, 64)
    _, before = ivf.search(q_rgb, q_dep, 0.5, k=5)
    ivf.set_search(nprobe=1, rerank=5)
    assert (ivf.nprobe, ivf.rerank) == (1, 5)
    _, after = ivf.search(q_rgb, q_dep, 0.5, k=5)
    assert not np.array_equal(before, after)                       # one list probed finds less
    with pytest.raises(ValueError, match="no inverted lists"):
        FusedIndex(M_rgb, M_dep, backend="numpy").set_search(nprobe=4)
