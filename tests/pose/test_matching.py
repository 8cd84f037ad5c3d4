"""Local features (OpenCV SIFT/ORB/ASIFT) and mutual-ratio matching, on real kitchen frames."""
from __future__ import annotations

import numpy as np
import pytest
from rgbd_reloc.runtime.core.geometry import lift_keypoints, transform
from rgbd_reloc.runtime.features.base import Features
from rgbd_reloc.runtime.features.opencv import make_opencv_extractor, root_sift, stretch_contrast
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.pose.matching import distance_matrix, match_descriptors, match_mutual
from tolerances import UNIT_NORM_ATOL


@pytest.fixture(scope="module")
def kitchen(kitchen_dir):
    return open_frames(kitchen_dir)


def _unit(rng, n, d=128):
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


# --------------------------------------------------------------------------- matching, generated data


def test_mutual_matching_recovers_a_permutation():
    rng = np.random.default_rng(0)
    a = _unit(rng, 300)
    perm = rng.permutation(300)
    b = a[perm] + 0.01 * rng.normal(size=(300, 128)).astype(np.float32)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    m = match_descriptors(a, b, ratio=0.9)
    assert len(m) == 300
    assert np.array_equal(perm[m[:, 1]], m[:, 0])


def test_blocks_and_a_worker_thread_give_the_same_matches():
    """The similarity rows go in blocks, half in a worker when one is given: the same pairs as one
    whole matrix would give (checked against it computed here), for sizes around the block size."""
    from concurrent.futures import ThreadPoolExecutor
    rng = np.random.default_rng(3)
    with ThreadPoolExecutor(1) as ex:
        for nq, nk in ((2000, 1800), (600, 700), (255, 3), (513, 1)):
            a, b = _unit(rng, nq, 64), _unit(rng, nk, 64)
            k = min(nq, nk) // 2
            b[:k] = a[:k] + 0.05 * rng.normal(size=(k, 64)).astype(np.float32)
            b /= np.linalg.norm(b, axis=1, keepdims=True)
            S = a @ b.T
            nn = S.argmax(1)
            mutual = S.argmax(0)[nn] == np.arange(nq)
            d = np.sqrt(np.maximum(2 - 2 * np.sort(S, axis=1)[:, ::-1][:, :2], 0))
            keep = mutual & ((d[:, 0] < 0.9 * d[:, 1]) if nk > 1 else True)
            want = np.stack([np.flatnonzero(keep), nn[keep]], 1)
            plain, threaded = match_descriptors(a, b, ratio=0.9), match_descriptors(a, b, ratio=0.9, executor=ex)
            assert np.array_equal(plain, want) and np.array_equal(threaded, want), (nq, nk)
            assert len(want) >= min(k, 1)


def test_ratio_test_rejects_ambiguous_and_mutual_rejects_one_sided():
    rng = np.random.default_rng(1)
    a = _unit(rng, 50)
    # keyframe: two equally near copies of query 0 (ambiguous), exact copies of 1..49
    noise = 0.05 * rng.normal(size=(2, 128)).astype(np.float32)
    b = np.concatenate([a[:1] + noise[:1], a[:1] + noise[1:], a[1:]])
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    m = match_descriptors(a, b, ratio=0.8)
    assert 0 not in m[:, 0]
    assert len(m) == 49
    # one-sided: two queries whose nearest keyframe descriptor is the same -> at most one survives
    q = np.stack([a[5], a[5] * 0.9 + 0.1 * a[6]])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    m2 = match_descriptors(q, a, ratio=1.0)
    assert m2.tolist() == [[0, 5]]


def test_hamming_distance_equals_popcount_of_xor():
    rng = np.random.default_rng(2)
    a = rng.integers(0, 256, size=(40, 32), dtype=np.uint8)
    b = rng.integers(0, 256, size=(30, 32), dtype=np.uint8)
    ref = np.unpackbits(a[:, None, :] ^ b[None, :, :], axis=2).sum(2)
    assert np.array_equal(distance_matrix(a, b), ref)
    b[7] = a[3]
    m = match_descriptors(a, b, ratio=0.8)
    assert [3, 7] in m.tolist()


def test_empty_and_single_and_mismatched_inputs():
    e = Features.empty(128)
    rng = np.random.default_rng(3)
    f = Features(np.zeros((5, 2), np.float32), _unit(rng, 5), np.ones(5, np.float32))
    assert match_mutual(e, f).shape == (0, 2)
    assert match_mutual(f, e).shape == (0, 2)
    one = f.subset(slice(0, 1))
    assert match_mutual(f, one, ratio=0.8).tolist() == [[0, 0]]
    with pytest.raises(ValueError, match="binary"):
        match_descriptors(rng.integers(0, 255, (3, 32), dtype=np.uint8), _unit(rng, 3, 32))
    with pytest.raises(ValueError, match="sizes differ"):
        match_descriptors(_unit(rng, 3, 64), _unit(rng, 3, 128))


# --------------------------------------------------------------------------- extractors, real frames


def test_root_sift_is_unit_norm_and_stretch_brightens_dark_images():
    rng = np.random.default_rng(4)
    d = root_sift(rng.uniform(0, 50, size=(10, 128)))
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=UNIT_NORM_ATOL)
    dark = (rng.uniform(0, 1, (60, 80)) * 40).astype(np.uint8)
    s = stretch_contrast(dark)
    assert s.max() >= 200 and np.percentile(s, 50) > 2 * np.percentile(dark, 50)


def test_unknown_extractor_is_refused():
    with pytest.raises(ValueError, match="unknown OpenCV feature"):
        make_opencv_extractor("surf", 100)


@pytest.mark.parametrize("name,min_good", [("sift", 150), ("orb", 80)])
def test_matches_between_neighbouring_kitchen_frames_are_geometrically_right(kitchen, name, min_good):
    """Matches of frames 410 and 414: lifted with depth and moved by the ground-truth poses, the
    matched points must coincide (within 5 cm) for most matches."""
    ext = make_opencv_extractor(name, 1500)
    a, b = kitchen[410], kitchen[414]
    fa, fb = ext(a.color()), ext(b.color())
    assert 500 <= len(fa) <= 1500 and fa.keypoints.dtype == np.float32
    assert fa.binary == (name == "orb")
    if not fa.binary:
        assert np.allclose(np.linalg.norm(fa.descriptors, axis=1), 1.0, atol=1e-4)
    m = match_mutual(fa, fb, ratio=0.9 if name == "sift" else 0.9)
    Pa, va = lift_keypoints(fa.keypoints[m[:, 0]], a.depth(), a.intrinsics)
    Pb, vb = lift_keypoints(fb.keypoints[m[:, 1]], b.depth(), b.intrinsics)
    ok = va & vb
    err = np.linalg.norm(transform(a.pose, Pa[ok]) - transform(b.pose, Pb[ok]), axis=1)
    good = int((err < 0.05).sum())
    assert good >= min_good
    assert good / ok.sum() >= 0.8


def test_asift_finds_more_keypoints_than_its_sift_budget(kitchen):
    ext = make_opencv_extractor("asift", 3000)
    f = ext(kitchen[410].color())
    assert 1000 <= len(f) <= 3000
    assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-4)
    img = kitchen[410].color()
    assert (f.keypoints[:, 0] >= 0).all() and (f.keypoints[:, 0] < img.shape[1]).all()
    assert (f.keypoints[:, 1] >= 0).all() and (f.keypoints[:, 1] < img.shape[0]).all()


def test_binary_matcher_agrees_with_a_numpy_reference():
    rng = np.random.default_rng(5)
    a = rng.integers(0, 256, size=(400, 32), dtype=np.uint8)
    b = a.copy()
    b[150:] = rng.integers(0, 256, size=(250, 32), dtype=np.uint8)
    flip = rng.integers(0, 256, size=(150, 32), dtype=np.uint8) & rng.integers(0, 256, size=(150, 32), dtype=np.uint8) \
        & rng.integers(0, 256, size=(150, 32), dtype=np.uint8)       # flip about 1/8 of the bits
    b[:150] ^= flip
    D = distance_matrix(a, b).astype(float)
    rows = np.arange(len(a))
    nn = D.argmin(1)
    d1 = D[rows, nn]
    mutual = d1 <= D.min(0)[nn]
    D[rows, nn] = np.inf
    keep = mutual & (d1 < 0.8 * D.min(1))
    ref = set(zip(rows[keep].tolist(), nn[keep].tolist()))
    got = set(map(tuple, match_descriptors(a, b, ratio=0.8).tolist()))
    assert got == ref and len(ref) >= 140
