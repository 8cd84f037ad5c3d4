"""Synthetic scenes: exact depth and poses, determinism, the sensor-noise model, the demo scene."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from rgbd_reloc.export.synth.cli import main as synth_main
from rgbd_reloc.export.synth.noise import DepthNoise, apply_depth_noise, depth_edges, image_motion, motion_blur
from rgbd_reloc.export.synth.scene import SceneConfig, build_scene, make_config, render_scene
from rgbd_reloc.export.synth.trajectory import camera_pose
from rgbd_reloc.runtime.core import geometry as g
from rgbd_reloc.runtime.io.demo import demo_dir
from rgbd_reloc.runtime.io.frames import open_frames
from tolerances import SUCCESS_DEG, SUCCESS_M


@pytest.fixture(scope="module")
def scene():
    """Room of seed 0 at 160x120, exact depth, no colour noise."""
    return build_scene(0, "test", map_frames=48, query_frames=12)


@pytest.fixture(scope="module")
def scene640():
    return build_scene(1, "default", map_frames=30, depth_noise=None, color_noise=0.0)


def _reprojection_residuals(sc, name_i, i, name_j, j):
    ci, di, Ti = sc.frame(name_i, i)
    cj, dj, Tj = sc.frame(name_j, j)
    intr = sc.intrinsics
    P = g.backproject_depth(di, intr).reshape(-1, 3)
    P = P[di.reshape(-1) > 0]
    Q = g.transform(g.inv_se3(Tj) @ Ti, P)
    Q = Q[Q[:, 2] > 0.1]
    uv = g.project(Q, intr)
    zj, ok = g.sample_depth(dj, uv)
    return np.abs(zj[ok] - Q[ok, 2]), ok.mean()


@pytest.mark.parametrize("pair", [("map", 3, "map", 4), ("map", 20, "map", 22), ("query", 2, "map", None),
                                  ("query", 9, "map", None)])
def test_depth_agrees_with_poses(scene, pair):
    """Back-project frame i, move it by the ground-truth poses into frame j: frame j's depth."""
    ni, i, nj, j = pair
    if j is None:   # the map frame nearest to the query frame (1 m ~ 30 degrees)
        Tq = scene.poses(ni)[i]
        Tm = scene.poses("map")
        j = int(np.argmin(np.linalg.norm(Tm[:, :3, 3] - Tq[:3, 3], axis=1)
                          + np.array([g.rotation_error_deg(T, Tq) for T in Tm]) / 30))
    res, share = _reprojection_residuals(scene, ni, i, nj, j)
    assert share > 0.4, share                      # the frames overlap
    assert np.median(res) < 0.005, np.median(res)
    assert np.mean(res < 0.02) > 0.9


def test_depth_agrees_with_poses_at_640x480(scene640):
    res, share = _reprojection_residuals(scene640, "map", 5, "map", 6)
    assert share > 0.5
    assert np.median(res) < 1e-4, np.median(res)         # exact up to float32 rounding (measured 0.002 mm)
    assert np.percentile(res, 90) < 1e-3


@pytest.mark.parametrize("scale", [1.0, 0.25, 2.0])
def test_written_frames_agree_with_their_poses(tmp_path, scale):
    """The same check through the files: millimetre PNG depth and poses.txt read by open_frames,
    for the room as it is, as a desk (scale 0.25) and as a hall (scale 2)."""
    dirs = render_scene(tmp_path / "s", seed=4, conf="test", map_frames=40, query_frames=4, scale=scale)
    m, q = open_frames(dirs["map"]), open_frames(dirs["query"])
    for fi, fj in ((m[3], m[4]), (m[10], m[12]), (q[1], min(m, key=lambda f: np.linalg.norm(
            f.pose[:3, 3] - q[1].pose[:3, 3]) / scale + g.rotation_error_deg(f.pose, q[1].pose) / 30))):
        di, dj = fi.depth(), fj.depth()
        P = g.backproject_depth(di, m.intrinsics).reshape(-1, 3)[di.reshape(-1) > 0]
        Q = g.transform(g.inv_se3(fj.pose) @ fi.pose, P)
        Q = Q[Q[:, 2] > 0.1 * scale]
        z, ok = g.sample_depth(dj, g.project(Q, m.intrinsics))
        assert ok.mean() > 0.3
        assert np.median(np.abs(z[ok] - Q[ok, 2])) < 0.005 * max(scale, 0.5)


def test_scaled_scene_is_the_room_scaled():
    """scale s: the same images, depth times s, translations times s, rotations unchanged."""
    base = build_scene(2, "test", map_frames=6, query_frames=3, query_kinds=("fast",))
    for s in (0.25, 2.0):
        sc = build_scene(2, "test", map_frames=6, query_frames=3, query_kinds=("fast",), scale=s)
        for name in ("map", "query", "query-fast"):
            Pb, Ps = base.poses(name), sc.poses(name)
            assert np.allclose(Ps[:, :3, :3], Pb[:, :3, :3], atol=1e-12)
            assert np.allclose(Ps[:, :3, 3], s * Pb[:, :3, 3], atol=1e-9)
            assert np.array_equal(sc.times(name), base.times(name))
            for i in (0, 2):
                cb, db, _ = base.frame(name, i)
                cs, ds, _ = sc.frame(name, i)
                assert np.array_equal(cs, cb)
                assert np.allclose(ds, s * db, rtol=1e-6, atol=0)


def test_fronto_parallel_wall_depth_is_exact(scene):
    """A camera in the middle of the room looking straight at the wall y = 0 sees it at depth y."""
    r = scene.renderer
    (x0, y0, _), (x1, y1, z1) = r.scene.bounds
    pos = ((x0 + x1) / 2, 1.7, 1.5)
    out = r.render(camera_pose(pos, -np.pi / 2, 0.0))
    wall = out.face == 0          # the first rectangle is wall 0 (y = 0, seen from inside)
    assert wall.mean() > 0.2
    assert np.allclose(out.depth[wall], 1.7, atol=1e-4)
    assert (out.depth[out.face >= 0] <= 1.7 + 1e-4).all()    # nothing behind the wall
    assert out.depth.min() > 0                                  # a closed room: every pixel hits


@pytest.mark.parametrize("seed", [0, 18])
def test_no_spurious_near_surfaces(seed):
    """Walks keep clear of furniture, and rectangles seen edge-on never leak near depth."""
    sc = build_scene(seed, "test", map_frames=40, query_frames=20, queries=2)
    for name in ("query", "query2"):
        for T in sc.poses(name)[::2]:
            out = sc.renderer.render(T)
            assert out.depth.min() > 0.3, (name, out.depth.min())


def test_poses_are_rigid_and_inside_the_room(scene):
    (x0, y0, z0), (x1, y1, z1) = scene.renderer.scene.bounds
    for name in ("map", "query"):
        Ts = scene.poses(name)
        R = Ts[:, :3, :3]
        assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
        assert np.allclose(np.linalg.det(R), 1.0)
        p = Ts[:, :3, 3]
        assert (p[:, 0] > x0 + 0.3).all() and (p[:, 0] < x1 - 0.3).all()
        assert (p[:, 1] > y0 + 0.3).all() and (p[:, 1] < y1 - 0.3).all()
        assert (p[:, 2] > 0.8).all() and (p[:, 2] < z1 - 0.3).all()
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        assert step.max() < 5 * np.median(step)               # a smooth walk


def test_query_walks_differ_from_the_map_walk():
    sc = build_scene(3, "test", map_frames=60, query_frames=30, queries=2)
    m = sc.poses("map")[:, :3, 3]
    for name in ("query", "query2"):
        q = sc.poses(name)
        d = np.linalg.norm(q[:, None, :3, 3] - m[None], axis=2).min(axis=1)
        assert np.median(d) > 0.1, (name, np.median(d))       # other positions ...
        assert np.median(d) < 1.5                             # ... in the same room
    assert not np.allclose(sc.poses("query"), sc.poses("query2"))


def test_render_scene_is_deterministic_by_seed(tmp_path):
    a = render_scene(tmp_path / "a", seed=5, conf="test", map_frames=4, query_frames=2)
    b = render_scene(tmp_path / "b", seed=5, conf="test", map_frames=4, query_frames=2,
                     depth_noise=DepthNoise(), color_noise=1.5)
    c = render_scene(tmp_path / "c", seed=5, conf="test", map_frames=4, query_frames=2,
                     depth_noise=DepthNoise(), color_noise=1.5)
    d = render_scene(tmp_path / "d", seed=6, conf="test", map_frames=4, query_frames=2)
    assert set(a) == {"map", "query"}
    for name in ("map", "query"):
        fa, fb, fc, fd = (open_frames(x[name]) for x in (a, b, c, d))
        assert len(fa) == (4 if name == "map" else 2) and fa.has_poses
        for x, y, z, w in zip(fa, fb, fc, fd):
            assert y.color_path.read_bytes() == z.color_path.read_bytes()
            assert y.depth_path.read_bytes() == z.depth_path.read_bytes()
            assert np.array_equal(x.pose, y.pose)
            assert not np.array_equal(x.depth_raw(), y.depth_raw())   # noise on
            assert not np.array_equal(x.color(), w.color())          # another room
    # a finished scene is kept; an interrupted one continues to the same files
    (b["map"] / "depth" / "000003.png").unlink()
    lines = (b["map"] / "frames.csv").read_text().splitlines()
    (b["map"] / "frames.csv").write_text("\n".join(lines[:-1]) + "\n")
    (b["map"] / "poses.txt").write_text("\n".join((b["map"] / "poses.txt").read_text().splitlines()[:-1]) + "\n")
    render_scene(tmp_path / "b", seed=5, conf="test", map_frames=4, query_frames=2,
                 depth_noise=DepthNoise(), color_noise=1.5)
    assert (b["map"] / "depth" / "000003.png").read_bytes() == (c["map"] / "depth" / "000003.png").read_bytes()
    assert (b["map"] / "poses.txt").read_bytes() == (c["map"] / "poses.txt").read_bytes()
    with pytest.raises(FileExistsError, match="another seed"):
        render_scene(tmp_path / "a", seed=7, conf="test", map_frames=4, query_frames=2)
    info = json.loads((tmp_path / "a" / "scene.json").read_text())
    assert info["seed"] == 5 and info["config"]["map_frames"] == 4


def test_scene_json_config_gives_back_the_scene(tmp_path):
    """scene.json's "config" read back (``SceneConfig.from_dict``) rebuilds the same walks; a
    hand-held walk's depth poses are its poses ``depth_delay`` later, a loop walk's its poses."""
    conf = make_config("test", map_frames=4, query_frames=3, query_kinds=("fast",), scale=2.0,
                       depth_noise=DepthNoise())
    render_scene(tmp_path, seed=4, conf=conf)
    back = SceneConfig.from_dict(json.loads((tmp_path / "scene.json").read_text())["config"])
    assert back == conf
    assert SceneConfig.from_dict(make_config("test").to_dict()) == make_config("test")
    sc = build_scene(4, back)
    written = open_frames(tmp_path / "query-fast")
    assert np.allclose(sc.poses("query-fast"), [f.pose for f in written], atol=1e-6)
    walk, times = sc.paths["query-fast"], sc.times("query-fast")
    later = walk.pose_at(times + conf.hand.depth_delay)
    assert np.allclose(sc.depth_poses("query-fast")[:, :3, :3], later[:, :3, :3])
    assert np.allclose(sc.depth_poses("query-fast")[:, :3, 3], 2.0 * later[:, :3, 3])
    assert not np.allclose(sc.depth_poses("query-fast"), sc.poses("query-fast"), atol=1e-4)
    assert np.array_equal(sc.depth_poses("map"), sc.poses("map"))


def test_rooms_vary_across_seeds():
    descs = [build_scene(s, "test").renderer.scene.description for s in range(4)]
    sizes = {tuple(d["size_m"]) for d in descs}
    assert len(sizes) == 4
    assert all(d["rectangles"] > 80 and d["pictures"] >= 2 for d in descs), descs


def test_bad_configuration_is_refused():
    with pytest.raises(KeyError, match="unknown scene configuration"):
        make_config("huge")
    with pytest.raises(TypeError, match="unknown scene setting"):
        make_config("test", frames=3)
    with pytest.raises(ValueError, match="color_ext"):
        make_config("test", color_ext=".bmp")


# --------------------------------------------------------------------------- the sensor model


@pytest.fixture(scope="module")
def clean(scene640):
    """The exact render (and pose) of the map frame, of every third, with the most varied depth."""
    outs = [scene640.renderer.render(T) for T in scene640.poses("map")[::3]]
    k = int(np.argmax([np.std(o.depth) for o in outs]))
    return outs[k], scene640.poses("map")[3 * k]


def test_axial_noise_grows_with_z_squared(clean):
    out = clean[0]
    conf = DepthNoise(edge_drop=0, grazing_cos=0, dropout=0, inv_depth_step=0, min_range=0.1, max_range=20)
    noisy = apply_depth_noise(out.depth, out.cos_incidence, np.random.default_rng(0), conf)
    z = out.depth
    ok = (z > 0) & (noisy > 0)
    err = (noisy - z)[ok]
    zz = z[ok]
    checked = 0
    for lo in np.arange(0.5, 6.0, 0.5):
        sel = (zz >= lo) & (zz < lo + 0.5)
        if sel.sum() < 2000:
            continue
        expected = np.sqrt(np.mean(conf.sigma(zz[sel]) ** 2))
        assert np.std(err[sel]) == pytest.approx(expected, rel=0.1), lo
        assert abs(np.mean(err[sel])) < 0.1 * expected
        checked += 1
    assert checked >= 3
    near, far = conf.sigma(1.0), conf.sigma(3.0)
    assert far / near > 3                     # 3 m is much noisier than 1 m


def test_scaled_sensor_is_the_sensor_scaled_with_the_room(clean):
    """DepthNoise.scaled(s) does at s z what DepthNoise does at z: sigma_s(z) = s sigma(z / s), the
    ranges times s, the disparity lattice 1/s as fine; the same draws give s times the depth."""
    out = clean[0]
    base = DepthNoise(min_range=0.5, max_range=4.0, dropout=0.01)
    z = np.linspace(0.5, 6.0, 12)
    for s in (0.25, 2.0):
        sc = base.scaled(s)
        assert np.allclose(sc.sigma(s * z), s * base.sigma(z))
        assert (sc.min_range, sc.max_range) == pytest.approx((0.5 * s, 4.0 * s))
        assert sc.inv_depth_step == pytest.approx(base.inv_depth_step / s)
        assert (sc.edge_jump, sc.edge_px, sc.edge_drop, sc.grazing_cos, sc.dropout) == \
            (base.edge_jump, base.edge_px, base.edge_drop, base.grazing_cos, base.dropout)
        a = apply_depth_noise(out.depth, out.cos_incidence, np.random.default_rng(3), base)
        b = apply_depth_noise(out.depth * np.float32(s), out.cos_incidence, np.random.default_rng(3), sc)
        both = (a > 0) & (b > 0)
        assert np.mean((a > 0) == (b > 0)) > 0.999                  # the same holes
        rel = np.abs(b[both] - s * a[both]) / (s * a[both])
        assert np.mean(rel < 1e-4) > 0.99                            # the same depth, times s
    with pytest.raises(ValueError, match="positive"):
        base.scaled(0)


def test_holes_ranges_and_quantisation(clean):
    out = clean[0]
    z = out.depth
    lo, hi = (float(x) for x in np.quantile(z[z > 0], [0.15, 0.85]))
    conf = DepthNoise(min_range=lo, max_range=hi, edge_drop=0.8, dropout=0.01)
    noisy = apply_depth_noise(z, out.cos_incidence, np.random.default_rng(1), conf)
    assert (noisy[(z > hi) | (z < lo)] == 0).all()                     # out of range: no depth
    edges = depth_edges(z, conf.edge_jump, conf.edge_px)
    inside = (z > lo + 0.1) & (z < hi - 0.1)
    graze = out.cos_incidence < conf.grazing_cos
    e = edges & inside & ~graze
    assert e.sum() > 200
    assert np.mean(noisy[e] == 0) == pytest.approx(1 - 0.2 * 0.99, abs=0.06)   # edge holes
    plain = inside & ~edges & ~graze
    plain &= cv2.erode(plain.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert np.mean(noisy[plain] == 0) == pytest.approx(0.01, abs=0.005)        # random dropout
    if graze.any():
        assert (noisy[graze] == 0).all()
    v = noisy[noisy > 0].astype(np.float64)
    k = (1.0 / v) / conf.inv_depth_step
    assert np.abs(k - np.round(k)).max() < 0.02                        # 1/z on the disparity lattice
    zm = float(np.median(v))
    levels = np.unique(v[np.abs(v - zm) < 0.1])
    assert np.diff(levels).min() == pytest.approx(zm ** 2 * conf.inv_depth_step, rel=0.15)   # ~1.1 cm at 2 m


def test_motion_blur_follows_image_motion(scene640, clean):
    out, T = clean
    turn = np.eye(4)
    turn[:3, :3] = g.rotvec_to_R([0.0, 0.02, 0.0])      # pan right by 0.02 rad about the camera y axis
    m = image_motion(out.depth, T, T @ turn, scene640.renderer.K)
    # every pixel moves left by f * 0.02 at the centre, up to (1 + x^2) times that off-centre
    assert -1.2 * 525.0 * 0.02 < m[0] < -525.0 * 0.02 and abs(m[1]) < 1.0
    # on white noise, a blur along (dx, 0) correlates pixels along x, not along y
    noise = np.random.default_rng(0).integers(0, 256, (200, 200, 3)).astype(np.uint8)
    b = motion_blur(noise, m).astype(np.float64)[20:-20, 20:-20, 0]
    corr = lambda a, c: np.corrcoef(a.ravel(), c.ravel())[0, 1]  # noqa: E731
    assert corr(b[:, 1:], b[:, :-1]) > 0.85
    assert abs(corr(b[1:, :], b[:-1, :])) < 0.1
    assert abs(corr(b[:, 13:], b[:, :-13])) < 0.1          # no correlation beyond the blur length
    gray0 = cv2.cvtColor(out.color, cv2.COLOR_BGR2GRAY).astype(np.float32)
    gray1 = cv2.cvtColor(motion_blur(out.color, m), cv2.COLOR_BGR2GRAY).astype(np.float32)
    assert np.abs(np.diff(gray1, axis=1)).mean() < 0.6 * np.abs(np.diff(gray0, axis=1)).mean()
    assert np.array_equal(motion_blur(out.color, np.array([0.3, 0.2])), out.color)


# --------------------------------------------------------------------------- the embedded demo


def test_demo_scene_opens_with_poses():
    root = demo_dir()
    m, q = open_frames(root / "map"), open_frames(root / "query")
    assert len(m) >= 30 and len(q) >= 10
    assert m.pose_coverage == 1.0 and q.pose_coverage == 1.0
    assert m.intrinsics == q.intrinsics and m.intrinsics.width == 320
    d = q[0].depth()
    assert d.shape == (240, 320) and 0.9 < (d > 0).mean() < 1.0
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    assert size < 5e6, size


def test_demo_queries_localize_with_sift():
    """Every demo query localizes against its nearest map frame with SIFT + RANSAC-Kabsch."""
    root = demo_dir()
    m, q = open_frames(root / "map"), open_frames(root / "query")
    sift = cv2.SIFT_create(1000)

    def feats(fr):
        kp, d = sift.detectAndCompute(cv2.cvtColor(fr.color(), cv2.COLOR_BGR2GRAY), None)
        return np.array([k.pt for k in kp], np.float32).reshape(-1, 2), d

    mpos = np.array([f.pose[:3, 3] for f in m])
    good = 0
    for fr in q:
        j = int(np.argmin(np.linalg.norm(mpos - fr.pose[:3, 3], axis=1)
                          + np.array([g.rotation_error_deg(k.pose, fr.pose) for k in m]) / 100))
        uq, dq = feats(fr)
        uk, dk = feats(m[j])
        pairs = [a for a, b in cv2.BFMatcher(cv2.NORM_L2).knnMatch(dq, dk, k=2) if a.distance < 0.8 * b.distance]
        iq = np.array([a.queryIdx for a in pairs])
        ik = np.array([a.trainIdx for a in pairs])
        Pq, vq = g.lift_keypoints(uq[iq], fr.depth(), q.intrinsics)
        Pk, vk = g.lift_keypoints(uk[ik], m[j].depth(), m.intrinsics)
        v = vq & vk
        r = g.ransac_kabsch(Pq[v], g.transform(m[j].pose, Pk[v]), threshold=0.05, confidence=0.999,
                            max_iterations=2000, seed=0)
        if r is not None and g.translation_error(r.T, fr.pose) < SUCCESS_M and g.rotation_error_deg(r.T, fr.pose) < SUCCESS_DEG:
            good += 1
    assert good >= 0.9 * len(q), good


# --------------------------------------------------------------------------- CLI and figure


def test_cli_scene_and_figure(tmp_path, capsys):
    assert synth_main(["scene", str(tmp_path / "s"), "--conf", "test", "--seed", "2", "--map-frames", "3",
                       "--query-frames", "2", "--queries", "2", "--jpg"]) == 0
    outp = capsys.readouterr().out
    assert "query2" in outp
    src = open_frames(tmp_path / "s" / "query2")
    assert len(src) == 2 and src[0].color_path.suffix == ".jpg"
    assert synth_main(["scene", str(tmp_path / "s"), "--conf", "test", "--seed", "3"]) == 2
    assert "another seed" in capsys.readouterr().err
    assert synth_main(["figure", str(tmp_path / "fig.png"), "--seeds", "4"]) == 0
    img = cv2.imread(str(tmp_path / "fig.png"))
    assert img.shape == (240, 4 * 320, 3)


def test_cli_help():
    r = subprocess.run([sys.executable, "-m", "rgbd_reloc.export.synth.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "reloc-synth" in r.stdout and "demo" in r.stdout
