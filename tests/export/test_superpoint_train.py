"""reloc-train superpoint: the synthetic shapes and their labels, the label layout against the
network's output layout, the losses, a short MagicPoint run that learns, exact resume, the
adapt and superpoint stages end to end, the export of a trained checkpoint through the runtime's
extractor, and the keypoint evaluation's protocols on real kitchen frames."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from rgbd_reloc.export import sp_losses as L
from rgbd_reloc.export.homography import motion_blur, sample_homography, warp_image, warp_points
from rgbd_reloc.export.keypoint_eval import evaluate, pair_scores, project_with_depth
from rgbd_reloc.export.shapes import KINDS, draw_shape
from rgbd_reloc.export.superpoint import SuperPoint, load_superpoint
from rgbd_reloc.export.superpoint_train import (adapt, learning_rate, read_checkpoint, read_labels,
                                                stage_config, train_magicpoint)
from rgbd_reloc.export.train import main as train_main
from rgbd_reloc.export.xfeat import depth_to_space
from rgbd_reloc.runtime.features.base import Features

QUIET = dict(log=lambda *a: None)


def same_weights(a: dict, b: dict) -> bool:
    """Two checkpoints (``read_checkpoint``) hold bit-equal weights."""
    return all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])


def test_shapes_label_only_visible_structure():
    rng = np.random.default_rng(0)
    for kind in KINDS:
        for _ in range(20):
            img, pts = draw_shape(rng, kind, 120, 160)
            assert img.shape == (120, 160) and img.dtype == np.uint8
            assert np.all((pts >= 0) & (pts <= [159, 119]))
            if kind in ("ellipses", "noise"):
                assert len(pts) == 0
                continue
            if kind in ("polygon", "cube", "star"):
                assert len(pts) >= 3, kind
            # every corner sits on drawn structure: the image varies within 4 px of it (the
            # tolerance of the held-out figures)
            for x, y in pts:
                x, y = int(round(x)), int(round(y))
                win = img[max(0, y - 4):y + 5, max(0, x - 4):x + 5].astype(float)
                assert win.max() - win.min() >= 15, (kind, x, y)


def test_homography_keeps_every_pixel_sourced_and_moves_points():
    rng = np.random.default_rng(1)
    for _ in range(20):
        H = sample_homography(rng, 120, 160)
        cover = warp_image(np.full((120, 160), 255, np.uint8), H, interpolation=cv2.INTER_NEAREST)
        assert (cover > 0).mean() > 0.99
        dot = np.zeros((120, 160), np.float32)
        x, y = rng.integers(30, 130), rng.integers(30, 90)
        dot[y, x] = 1.0
        dot = cv2.GaussianBlur(dot, (0, 0), 2.0)
        w = warp_image(dot, H)
        q = warp_points(H, [[x, y]])[0]
        if 0 <= q[0] < 160 and 0 <= q[1] < 120 and w.max() > 0:
            peak = np.unravel_index(np.argmax(w), w.shape)
            assert abs(peak[1] - q[0]) <= 1.5 and abs(peak[0] - q[1]) <= 1.5


def test_motion_blur_streaks_reach_the_configured_length():
    # a dot smeared into a streak: its extent along the streak is the streak's length
    dot = np.zeros((61, 61), np.float32)
    dot[30, 30] = 1.0
    for max_blur, lo, hi in ((7, 5.5, 9.0), (21, 17.0, 24.0)):
        rng = np.random.default_rng(3)
        lengths = []
        for _ in range(100):
            ys, xs = np.nonzero(motion_blur(rng, dot, max_blur) > 1e-3)
            pts = np.c_[xs, ys].astype(np.float64)
            lengths.append(np.linalg.norm(pts.max(0) - pts.min(0)))
        assert min(lengths) >= 2.0 and lo <= max(lengths) <= hi, (max_blur, min(lengths), max(lengths))
    assert train_main(["superpoint", "--stage", "magicpoint", "--out", "unused", "--max-blur", "1"]) == 2


def test_cell_labels_follow_the_networks_layout():
    """A keypoint's class is the channel whose probability ``depth_to_space`` puts at its pixel."""
    rng = np.random.default_rng(2)
    pts = rng.uniform([0, 0], [159, 119], (40, 2)).round()
    kmap = L.keypoint_map([pts], 120, 160)
    labels = L.cell_labels(kmap)
    onehot = torch.nn.functional.one_hot(labels, 65).permute(0, 3, 1, 2).float()
    back = depth_to_space(onehot[:, :64])
    # each labelled pixel is a keypoint, every cell with keypoints has exactly one labelled
    assert torch.all(back[kmap == 0] == 0)
    occupied = kmap.reshape(1, 15, 8, 20, 8).amax((2, 4))
    assert int(back.sum()) == int(occupied.sum())
    assert torch.equal(labels == 64, occupied[0][None] == 0)


def test_descriptor_loss_prefers_corresponding_cells():
    torch.manual_seed(0)
    d = torch.randn(2, 32, 15, 20)
    H = torch.from_numpy(np.stack([np.eye(3)] * 2))
    warped = L.warp_torch(H, L.cell_centres(15, 20))
    same, pos = L.descriptor_loss(d, d, warped)
    shuffled, _ = L.descriptor_loss(d, d[:, :, torch.randperm(15)], warped)
    assert pos == pytest.approx(1 / 300)          # under the identity a cell's positive is itself
    assert float(same) < 0.1 * float(shuffled)


def test_magicpoint_learns(tmp_path):
    c = stage_config("magicpoint", "cpu", steps=120, batch=8, log_every=20, eval_every=60, save_every=30,
                     eval_images=32)
    train_magicpoint(tmp_path / "a", c, **QUIET)
    log = [json.loads(x) for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    first, last = log[0], log[-1]
    losses = [e["loss"] for e in log if "loss" in e]
    assert losses[-1] < 0.2 * losses[0], losses
    # the strongest peaks move onto the true corners (the threshold's figures need longer runs)
    assert last["top_k_precision"] > 3 * first["top_k_precision"] and last["top_k_precision"] > 0.1, (first, last)


def test_magicpoint_resumes_exactly(tmp_path):
    torch.set_num_threads(1)          # one thread: the same float reduction order in both runs
    kw = dict(batch=4, log_every=10, eval_every=20, save_every=10, eval_images=8)
    ck = train_magicpoint(tmp_path / "a", stage_config("magicpoint", "cpu", steps=20, **kw), **QUIET)
    train_magicpoint(tmp_path / "b", stage_config("magicpoint", "cpu", steps=10, **kw), **QUIET)
    ckb = train_magicpoint(tmp_path / "b", stage_config("magicpoint", "cpu", steps=20, **kw), resume=True, **QUIET)
    sa, sb = read_checkpoint(ck), read_checkpoint(ckb)
    assert sa["step"] == sb["step"] == 20
    assert same_weights(sa, sb)
    # and the run is the seed's: a second straight run has the same weights
    ck2 = train_magicpoint(tmp_path / "c", stage_config("magicpoint", "cpu", steps=20, **kw), **QUIET)
    s2 = read_checkpoint(ck2)
    assert same_weights(sa, s2)


def test_a_falling_learning_rate_is_followed_and_resumed_exactly(tmp_path):
    """--lr-end: a half cosine from lr at the first step to lr_end at the last, the rate each step
    used in the log, and a run stopped part way and resumed ends with the straight run's weights."""
    c = stage_config("magicpoint", "cpu", steps=20, batch=4, lr=1e-3, lr_end=1e-5, log_every=5,
                     eval_every=20, save_every=5, eval_images=8)
    rates = [learning_rate(c, s) for s in range(20)]
    assert rates[0] == pytest.approx(1e-3) and rates[-1] == pytest.approx(1e-5)
    assert all(a > b for a, b in zip(rates, rates[1:]))
    assert rates[10] == pytest.approx(1e-5 + 0.5 * (1e-3 - 1e-5) * (1 + np.cos(np.pi * 10 / 19)))
    assert learning_rate(stage_config("magicpoint", "cpu", lr=2e-3), 999) == 2e-3   # constant without lr_end
    with pytest.raises(ValueError, match="lr_end"):
        stage_config("magicpoint", "cpu", lr=1e-3, lr_end=2e-3)
    torch.set_num_threads(1)
    ck = train_magicpoint(tmp_path / "a", c, **QUIET)
    log = [json.loads(x) for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert [e["lr"] for e in log if "lr" in e] == [float(f"{rates[s - 1]:.4g}") for s in (5, 10, 15, 20)]

    class Stop(Exception):
        pass

    def stop_at_15(msg):              # the run dies at step 15, before its checkpoint: step 10 is the last
        if '"step": 15' in msg:
            raise Stop

    with pytest.raises(Stop):
        train_magicpoint(tmp_path / "b", c, log=stop_at_15)
    assert read_checkpoint(tmp_path / "b" / "checkpoint.pt")["step"] == 10
    ckb = train_magicpoint(tmp_path / "b", c, resume=True, **QUIET)
    sa, sb = read_checkpoint(ck), read_checkpoint(ckb)
    assert same_weights(sa, sb)
    assert sb["optimizer"]["param_groups"][0]["lr"] == pytest.approx(1e-5)


@pytest.fixture(scope="module")
def detector(tmp_path_factory):
    out = tmp_path_factory.mktemp("mp")
    c = stage_config("magicpoint", "cpu", steps=60, batch=4, log_every=30, eval_every=60, eval_images=8)
    return train_magicpoint(out, c, **QUIET)


def test_adapt_and_superpoint_stages(tmp_path, detector):
    rng = np.random.default_rng(3)
    imgs = np.stack([draw_shape(rng, k, 120, 160)[0] for k in KINDS * 5])
    # a 60-step detector is not yet confident: a low threshold, to test the mechanics
    c = stage_config("adapt", "cpu", homographies=6, threshold=0.002)
    labels = adapt(detector, tmp_path / "adapt", c, images=imgs, **QUIET)
    images, kps = read_labels(tmp_path / "adapt")
    assert images.shape == (40, 120, 160) and len(kps) == 40
    info = json.loads((tmp_path / "adapt" / "adapt.json").read_text())
    assert info["keypoints_per_image"]["mean"] > 0
    # the superpoint stage through the CLI, from the detector the labels name
    code = train_main(["superpoint", "--stage", "superpoint", "--labels", str(tmp_path / "adapt"),
                       "--out", str(tmp_path / "sp"), "--steps", "20", "--batch", "4"])
    assert code == 0
    st = read_checkpoint(tmp_path / "sp" / "checkpoint.pt")
    assert st["stage"] == "superpoint" and st["step"] == 20 and st["extra"]["init"] == str(detector.resolve())
    log = [json.loads(x) for x in (tmp_path / "sp" / "log.jsonl").read_text().splitlines()]
    assert "heldout_nn_cell" in log[-1] and np.isfinite(log[-1]["descriptor"])
    assert labels.is_file()


@pytest.mark.parametrize("zoom", [1.0, 3.0])
def test_rgbd_pairs_correspond_on_rendered_frames(zoom):
    """Two frames of a training room: each cell of A lands on the same surface in B (grey patches
    around corresponding points agree far better than around random ones), also with the rooms'
    cameras narrowed (``zoom``); with B = A every cell with depth lands on itself."""
    from rgbd_reloc.export.sp_pairs import FAR, cell_points, correspondences, rgbd_pairs
    d = rgbd_pairs(3, 120, 160, seed=0, per_scene=3, zoom=zoom)
    assert d["images"].shape == (6, 120, 160) and d["warps"].shape == (6, 300, 2)
    assert np.array_equal(d["pairs"][:2], [[0, 1], [1, 0]])
    cen = cell_points(120, 160)
    rng = np.random.default_rng(0)
    ncc = {"match": [], "random": []}
    for k, (a, b) in enumerate(d["pairs"]):
        seen = (d["warps"][k] > FAR / 2).all(1)
        assert seen.mean() >= 0.25 and np.all(d["warps"][k][~seen] == FAR) and d["known"][k][seen].all()
        A, B = d["images"][a].astype(float), d["images"][b].astype(float)
        for (x, y), (u, v), ok in zip(cen.round().astype(int), d["warps"][k].round().astype(int), seen):
            if not (ok and 5 <= u < 155 and 5 <= v < 115 and 5 <= x < 155 and 5 <= y < 115):
                continue
            pa = A[y - 4:y + 5, x - 4:x + 5].ravel()
            for tag, (uu, vv) in (("match", (u, v)), ("random", (rng.integers(5, 155), rng.integers(5, 115)))):
                pb = B[vv - 4:vv + 5, uu - 4:uu + 5].ravel()
                pa0, pb0 = pa - pa.mean(), pb - pb.mean()
                ncc[tag].append(pa0 @ pb0 / (np.linalg.norm(pa0) * np.linalg.norm(pb0) + 1e-6))
    assert np.median(ncc["match"]) > 0.5 and np.median(ncc["random"]) < 0.2, \
        (np.median(ncc["match"]), np.median(ncc["random"]))
    from rgbd_reloc.runtime.core.camera import Intrinsics
    depth = np.full((480, 640), 2.0, np.float32)
    intr = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)
    w, known, seen = correspondences(depth, np.eye(4), depth, np.eye(4), intr, 120, 160)
    assert known.all() and seen.all() and np.abs(w - cen).max() < 1e-3


def test_zoomed_training_rooms_narrow_the_camera():
    from rgbd_reloc.export.sp_pairs import training_scene, zoom_factor
    rng = np.random.default_rng(4)
    f = np.array([zoom_factor(rng, 3.0) for _ in range(400)])
    assert f.min() >= 1.0 and f.max() <= 3.0 and abs(np.median(f) - np.sqrt(3.0)) < 0.15   # log-uniform
    state = rng.bit_generator.state
    assert zoom_factor(rng, 1.0) == 1.0 and rng.bit_generator.state == state     # no draw: labels as before
    with pytest.raises(ValueError):
        zoom_factor(rng, 0.5)
    a, b = training_scene(1000).intrinsics, training_scene(1000, 2.5).intrinsics
    assert (b.width, b.height) == (a.width, a.height) and b.fx == pytest.approx(2.5 * a.fx)


def test_superpoint_stage_learns_from_rgbd_pairs(tmp_path, detector):
    """Labels with RGB-D pairs: half of each batch is drawn from them, the held-out pairs are
    judged apart, and the descriptor loss on them falls."""
    from rgbd_reloc.export.superpoint_train import adapt_images, read_pairs, train_superpoint
    images, pairs = adapt_images(60, 120, 160, seed=0, log=lambda *a: None, rgbd=True)
    assert images.shape == (60, 120, 160) and len(pairs["pairs"]) == 40
    c = stage_config("adapt", "cpu", homographies=4, threshold=0.002)
    adapt(detector, tmp_path / "adapt", c, images=images, pairs=pairs, **QUIET)
    assert read_pairs(tmp_path / "adapt")["warps"].shape == (40, 300, 2)
    c = stage_config("superpoint", "cpu", steps=40, batch=4, log_every=20, eval_every=40, save_every=40)
    train_superpoint(tmp_path / "adapt", tmp_path / "sp", c, init=detector, **QUIET)
    log = [json.loads(x) for x in (tmp_path / "sp" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["heldout_rgbd_descriptor"] < log[0]["heldout_rgbd_descriptor"]
    assert 0.0 <= log[-1]["heldout_rgbd_nn_cell"] <= 1.0


def test_cli_errors(tmp_path, capsys):
    assert train_main(["superpoint", "--stage", "adapt", "--out", str(tmp_path)]) == 2
    assert "--detector" in capsys.readouterr().err
    assert train_main(["superpoint", "--stage", "superpoint", "--labels", str(tmp_path / "none"),
                       "--out", str(tmp_path / "o")]) == 2
    assert "no pseudo labels" in capsys.readouterr().err
    assert train_main(["superpoint", "--stage", "magicpoint", "--out", str(tmp_path), "--height", "100"]) == 2


def test_trained_checkpoint_exports_and_runs_in_the_runtime(tmp_path, detector, kitchen_dir):
    from rgbd_reloc.export.export_superpoint import export_superpoint
    from rgbd_reloc.runtime.features.local_onnx import OnnxLocalExtractor
    from rgbd_reloc.runtime.io.frames import open_frames
    net = load_superpoint(detector)
    assert isinstance(net, SuperPoint) and net.trained["stage"] == "magicpoint" and net.widths[0] == 16
    out = export_superpoint(detector, tmp_path / "sp.onnx")
    ex = OnnxLocalExtractor(out, top_k=500)
    assert ex.model.meta["name"] == "superpoint-rgbd-reloc-cpu" and ex.model.meta["trained"]["step"] == 60
    # ours: the top-k decides, not Magic Leap's threshold (a 60-step detector has few confident peaks)
    assert ex.model.meta["postprocess"]["threshold"] == 0.0
    img = open_frames(kitchen_dir)[0].color()
    f = ex(img)
    assert len(f) == 500 and f.descriptors.shape == (500, 256)
    # the ONNX probabilities are the torch module's
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)[None, None] / 255.0
    with torch.no_grad():
        prob_t = net(torch.from_numpy(gray))[0].numpy()
    prob_o = ex.model.run(gray)["keypoint_prob"]
    assert np.abs(prob_t - prob_o).max() < 1e-4


def test_keypoint_eval_protocols_on_kitchen(kitchen_dir):
    # identity: every keypoint repeats and matches itself
    kp = np.random.default_rng(0).uniform(0, 100, (50, 2)).astype(np.float32)
    d = np.random.default_rng(1).normal(size=(50, 8)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    f = Features(kp, d, np.ones(50, np.float32))
    ok = np.ones(50, bool)
    s = pair_scores(f, f, kp.astype(float), ok, kp.astype(float), ok, 3.0)
    assert s["repeated"] == s["kp"] == 100 and s["correct"] == s["matches"] == 50
    # depth projection with the identity pose returns the pixels themselves
    from rgbd_reloc.runtime.io.frames import open_frames
    fr = open_frames(kitchen_dir)[0]
    depth = fr.depth()
    ys, xs = np.nonzero(depth > 0)
    pts = np.stack([xs[::5000], ys[::5000]], 1).astype(np.float64)
    p, vis = project_with_depth(pts, depth, depth, fr.intrinsics.K, np.eye(4))
    assert vis.all() and np.abs(p - pts).max() < 1e-6
    # SIFT on real frames: far above chance on both protocols, and matches mostly correct
    res = evaluate(kitchen_dir, {"sift": "sift"}, pairs=4, gap=5, top_k=500)["methods"]["sift"]
    assert res["homography"]["repeatability"] > 0.4 and res["homography"]["match_precision"] > 0.7
    assert res["neighbours"]["matching_score"] > 0.1 and res["neighbours"]["match_precision"] > 0.4
