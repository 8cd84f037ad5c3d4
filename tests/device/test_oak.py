"""OAK / depthai v3: real depthai objects built on the host from real kitchen frames.

Colour and depth ImgFrames (every layout a device sends, with padded strides) convert back to the
same pixels; a realistic OAK-D calibration JSON read through dai.CalibrationHandler gives the right
intrinsics at the output resolution; a host-only depthai pipeline (ThreadedHostNode -> Sync) replays
recorded frames through the converter, into reloc-record and into the live loop; and with no device
attached (none is, here) reloc-record and reloc-run --live stop at once with one clear message.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

try:
    import depthai as dai
except ImportError as e:  # pragma: no cover - depends on the environment
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        raise
    pytest.skip(f"depthai is not installed ({e}): pip install 'rgbd-reloc[depthai]'", allow_module_level=True)

from rgbd_reloc.runtime.core.camera import Intrinsics
from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error
from rgbd_reloc.runtime.device import oak
from rgbd_reloc.runtime.io.frames import FrameWriter, open_frames
from tolerances import SUCCESS_DEG, SUCCESS_M

BIN = Path(sys.executable).parent
T = dai.ImgFrame.Type
NO_DEVICE = bool(not dai.Device.getAllAvailableDevices())


@pytest.fixture(scope="module")
def kitchen(kitchen_dir):
    return open_frames(kitchen_dir)


def _psnr(a, b) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0 ** 2 / mse)


# --------------------------------------------------------------------------- frames


def test_depthai_is_v3():
    assert dai.__version__.split(".")[0] == "3"
    assert oak.import_depthai() is dai


@pytest.mark.parametrize("ftype", ["BGR888i", "BGR888p", "RGB888i", "RGB888p"])
def test_colour_frames_give_identical_pixels(kitchen, ftype):
    for fr in (kitchen[0], kitchen[500]):
        bgr = fr.color()
        f = dai.ImgFrame()
        f.setCvFrame(bgr, getattr(T, ftype))
        out = oak.imgframe_to_color(f)
        assert out.dtype == np.uint8 and out.shape == (480, 640, 3) and out.flags.c_contiguous
        np.testing.assert_array_equal(out, bgr)


@pytest.mark.parametrize("ftype", ["NV12", "NV21", "YUV420p"])
def test_yuv_frames_match_depthai_and_the_image(kitchen, ftype):
    bgr = kitchen[300].color()
    f = dai.ImgFrame()
    f.setCvFrame(bgr, getattr(T, ftype))
    out = oak.imgframe_to_color(f)
    np.testing.assert_array_equal(out, f.getCvFrame())      # depthai's own conversion, to the bit
    assert _psnr(out, bgr) > 30.0                           # only 4:2:0 chroma subsampling is lost
    assert np.abs(out.astype(int) - bgr).mean() < 2.0


def test_gray_frame_becomes_three_equal_channels(kitchen):
    gray = cv2.cvtColor(kitchen[0].color(), cv2.COLOR_BGR2GRAY)
    f = dai.ImgFrame()
    f.setCvFrame(gray, T.GRAY8)
    out = oak.imgframe_to_color(f)
    for c in range(3):
        np.testing.assert_array_equal(out[:, :, c], gray)


def _padded(ftype, w, h, stride, planes, plane_rows):
    """An ImgFrame whose rows are ``stride`` bytes and whose planes start every ``plane_rows`` rows."""
    f = dai.ImgFrame()
    f.setType(ftype)
    f.setWidth(w)
    f.setHeight(h)
    f.setStride(stride)
    buf = np.full(plane_rows * stride * len(planes), 77, np.uint8)   # padding holds junk
    for k, p in enumerate(planes):
        rows = np.full((plane_rows, stride), 77, np.uint8)
        rows[:p.shape[0], :p.shape[1]] = p
        buf[k * plane_rows * stride:(k + 1) * plane_rows * stride] = rows.reshape(-1)
    fb = f.fb
    fb.p1Offset, fb.p2Offset, fb.p3Offset = 0, plane_rows * stride, 2 * plane_rows * stride
    f.fb = fb
    f.setData(buf)
    return f


def test_padded_strides_and_plane_gaps_are_honoured(kitchen):
    bgr = kitchen[700].color()
    h, w = bgr.shape[:2]
    f = _padded(T.BGR888i, w, h, 2048, [bgr.reshape(h, 3 * w)], h)
    np.testing.assert_array_equal(oak.imgframe_to_color(f), bgr)
    f = _padded(T.BGR888p, w, h, 768, [bgr[:, :, 0], bgr[:, :, 1], bgr[:, :, 2]], h + 16)
    np.testing.assert_array_equal(oak.imgframe_to_color(f), bgr)
    # NV12 as an ISP lays it out: 768-byte rows, the UV plane after 496 rows (480 aligned up).
    ref = dai.ImgFrame()
    ref.setCvFrame(bgr, T.NV12)
    flat = np.asarray(ref.getData()).reshape(-1)
    y, uv = flat[:w * h].reshape(h, w), flat[w * h:w * h * 3 // 2].reshape(h // 2, w)
    f = _padded(T.NV12, w, h, 768, [y, uv], 496)
    np.testing.assert_array_equal(oak.imgframe_to_color(f), oak.imgframe_to_color(ref))
    np.testing.assert_array_equal(oak.imgframe_to_color(f), f.getCvFrame())
    # RAW16 depth with padded rows.
    raw = kitchen[700].depth_raw()
    f = _padded(T.RAW16, w, h, 1536, [raw.view(np.uint8).reshape(h, 2 * w)], h)
    np.testing.assert_array_equal(oak.imgframe_to_depth_raw(f), raw)


def test_depth_frames_give_identical_millimetres_and_metres(kitchen):
    for fr in (kitchen[0], kitchen[999]):
        raw = fr.depth_raw()
        f = oak.depth_to_imgframe(raw, timestamp=12.5, sequence=7)
        assert f.getType() == T.RAW16 and (f.getWidth(), f.getHeight()) == (640, 480)
        got = oak.imgframe_to_depth_raw(f)
        assert got.dtype == np.uint16
        np.testing.assert_array_equal(got, raw)
        m = oak.imgframe_to_depth(f)
        assert m.dtype == np.float32
        np.testing.assert_array_equal(m == 0, raw == 0)
        np.testing.assert_allclose(m, raw.astype(np.float32) / 1000.0, rtol=0, atol=1e-6)
        assert oak.imgframe_timestamp(f) == pytest.approx(12.5) and f.getSequenceNum() == 7


def test_wrong_frames_are_refused_clearly(kitchen):
    g = dai.ImgFrame()
    g.setCvFrame(cv2.cvtColor(kitchen[0].color(), cv2.COLOR_BGR2GRAY), T.GRAY8)
    with pytest.raises(oak.DeviceError, match="expected RAW16"):
        oak.imgframe_to_depth_raw(g)
    with pytest.raises(oak.DeviceError, match="no size"):
        oak.imgframe_to_color(dai.ImgFrame())
    short = dai.ImgFrame()
    short.setType(T.BGR888i)
    short.setWidth(640)
    short.setHeight(480)
    short.setStride(1920)
    short.setData(np.zeros(1000, np.uint8))
    with pytest.raises(oak.DeviceError, match="too small"):
        oak.imgframe_to_color(short)


# --------------------------------------------------------------------------- calibration

RGB_K = [[1493.6, 0.0, 957.4], [0.0, 1492.9, 545.1], [0.0, 0.0, 1.0]]      # IMX378 at 1920x1080
MONO_K = [[798.2, 0.0, 652.7], [0.0, 798.6, 401.3], [0.0, 0.0, 1.0]]       # OV9282 at 1280x800


def _extr(to_socket, tx_cm, R=None):
    return {"lengthUnit": 1, "rotationMatrix": R or [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            "specTranslation": {"x": tx_cm, "y": 0.0, "z": 0.0}, "toCameraSocket": to_socket, "toDeviceId": "",
            "translation": {"x": tx_cm * 1.004, "y": 0.012, "z": -0.03}}


def _cam(K, w, h, hfov, extr, lens=0):
    dist = [-2.41, 7.93, 0.0007, -0.0011, -6.12, -2.47, 8.01, -6.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    return {"cameraType": 0, "distortionCoeff": dist, "extrinsics": extr, "height": h, "intrinsicMatrix": K,
            "lensPosition": lens, "specHfovDeg": hfov, "width": w}


def write_oakd_calibration(path: Path) -> Path:
    """An OAK-D-like EEPROM calibration JSON (version 7): rgb CAM_A, left CAM_B, right CAM_C."""
    no_link = {"lengthUnit": 1, "rotationMatrix": [], "specTranslation": {"x": 0.0, "y": 0.0, "z": 0.0},
               "toCameraSocket": -1, "toDeviceId": "", "translation": {"x": 0.0, "y": 0.0, "z": 0.0}}
    data = {
        "batchName": "", "batchTime": 1650000000, "boardConf": "IR-C00M00-00", "boardCustom": "",
        "boardName": "BW1098OBC", "boardOptions": 0, "boardRev": "R3M2E3", "deviceName": "",
        "hardwareConf": "F1-FV00-BC000", "productName": "OAK-D", "version": 7, "verticalCameraSocket": -1,
        "miscellaneousData": [], "stereoEnableDistortionCorrection": False, "stereoUseSpecTranslation": True,
        "housingExtrinsics": no_link, "imuExtrinsics": no_link,
        "cameraData": [
            [0, _cam(RGB_K, 1920, 1080, 68.7938, no_link, lens=135)],
            [1, _cam(MONO_K, 1280, 800, 71.86, _extr(2, -7.5))],
            [2, _cam(MONO_K, 1280, 800, 71.86, _extr(0, 3.75))],
        ],
        "stereoRectificationData": {"leftCameraSocket": 1, "rightCameraSocket": 2,
                                    "rectifiedRotationLeft": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                                    "rectifiedRotationRight": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]},
    }
    path.write_text(json.dumps(data, indent=1))
    return path


def test_calibration_json_gives_intrinsics_at_the_output_resolution(tmp_path):
    path = write_oakd_calibration(tmp_path / "calib.json")
    calib = oak.load_calibration(path)
    assert isinstance(calib, dai.CalibrationHandler)
    # What depthai read is what the file says.
    assert np.allclose(calib.getDistortionCoefficients(dai.CameraBoardSocket.CAM_A)[:5], [-2.41, 7.93, 0.0007, -0.0011, -6.12])
    E = np.asarray(calib.getCameraExtrinsics(dai.CameraBoardSocket.CAM_B, dai.CameraBoardSocket.CAM_C))
    assert E[0, 3] == pytest.approx(-7.5 * 1.004, abs=1e-4)
    assert calib.getBaselineDistance(dai.CameraBoardSocket.CAM_C, dai.CameraBoardSocket.CAM_B) == pytest.approx(7.5, abs=0.1)
    fx, fy, cx, cy = RGB_K[0][0], RGB_K[1][1], RGB_K[0][2], RGB_K[1][2]
    native = oak.intrinsics_from_calibration(calib, "rgb")
    assert native == Intrinsics(1920, 1080, fx, fy, cx, cy) or np.allclose(
        [native.fx, native.fy, native.cx, native.cy], [fx, fy, cx, cy], atol=1e-3)
    # Same aspect ratio: everything scales with the image.
    for w, h in [(1280, 720), (640, 360), (960, 540)]:
        s = w / 1920
        got = oak.intrinsics_from_calibration(path, dai.CameraBoardSocket.CAM_A, w, h)
        assert (got.width, got.height) == (w, h)
        assert np.allclose([got.fx, got.fy, got.cx, got.cy], [fx * s, fy * s, cx * s, cy * s], atol=1e-3)
    # 640x480 from the 16:9 calibration of a 4:3 sensor: 1/3 scale, 60 more rows above and below.
    got = oak.intrinsics_from_calibration(calib, "CAM_A", 640, 480)
    s = 1 / 3
    assert np.allclose([got.fx, got.fy, got.cx, got.cy], [fx * s, fy * s, cx * s, cy * s + 60.0], atol=1e-3)
    # The mono cameras at StereoDepth's usual 640x400.
    got = oak.intrinsics_from_calibration(calib, "left", 640, 400)
    assert np.allclose([got.fx, got.fy, got.cx, got.cy], np.array([798.2, 798.6, 652.7, 401.3]) / 2, atol=1e-3)


def test_bad_calibration_files_are_named(tmp_path):
    with pytest.raises(oak.DeviceError, match="nope.json: calibration file not found"):
        oak.load_calibration(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"version": 7,\n "cameraData": [\n')
    with pytest.raises(oak.DeviceError, match=r"bad.json:3: invalid JSON"):
        oak.load_calibration(bad)
    other = tmp_path / "other.json"
    other.write_text('{"width": 640}')
    with pytest.raises(oak.DeviceError, match="other.json: not a depthai calibration"):
        oak.load_calibration(other)
    path = write_oakd_calibration(tmp_path / "calib.json")
    with pytest.raises(oak.DeviceError, match="calib.json: no intrinsics for camera socket CAM_D"):
        oak.intrinsics_from_calibration(path, "CAM_D", 640, 480)
    with pytest.raises(oak.DeviceError, match="unknown camera socket"):
        oak.intrinsics_from_calibration(path, "front", 640, 480)


def test_intrinsics_travel_with_the_frame():
    K = np.array(RGB_K)
    # The colour output as the camera makes it: crop 1920x1080 to 4:3 (240 px each side), scale to 640x480.
    tr = dai.ImgTransformation(1920, 1080, K.tolist())
    tr.addCrop(240, 0, 1440, 1080)
    tr.addScale(640 / 1440, 480 / 1080)
    f = dai.ImgFrame()
    f.setCvFrame(np.zeros((480, 640, 3), np.uint8), T.BGR888i)
    assert oak.intrinsics_from_imgframe(f) is None            # a bare frame carries none
    f.setTransformation(tr)
    got = oak.intrinsics_from_imgframe(f)
    s = 640 / 1440
    assert (got.width, got.height) == (640, 480)
    assert np.allclose([got.fx, got.fy, got.cx, got.cy], [K[0, 0] * s, K[1, 1] * s, (K[0, 2] - 240) * s, K[1, 2] * s],
                       atol=1e-3)


def test_a_synchronised_group_becomes_one_rgbd_frame(kitchen):
    fr = kitchen[100]
    intr = kitchen.intrinsics
    raw = np.where(fr.depth_raw() == 65535, 0, fr.depth_raw()).astype(np.uint16)
    g = dai.MessageGroup()
    g["color"] = oak.color_to_imgframe(fr.color(), "BGR888i", 3.25, 41, intr)
    g["depth"] = oak.depth_to_imgframe(raw, 3.25, 41, intr)
    r = oak.group_to_rgbd(g)
    assert (r.sequence, r.timestamp, r.intrinsics, r.intrinsics_source) == (41, 3.25, intr, "frame")
    np.testing.assert_array_equal(r.depth_raw, raw)
    assert "alignment_warning" not in r.extra
    # Depth at half resolution (same aspect) is brought to the colour's size, nearest neighbour; depth
    # whose intrinsics disagree with colour's is flagged; colour without intrinsics takes the calibration's.
    half = cv2.resize(raw, (320, 240), interpolation=cv2.INTER_NEAREST)
    shifted = Intrinsics(640, 480, intr.fx, intr.fy, intr.cx + 12.0, intr.cy)
    g = dai.MessageGroup()
    g["color"] = oak.color_to_imgframe(fr.color(), "BGR888i", 3.25, 41)
    g["depth"] = oak.depth_to_imgframe(half, 3.25, 41, None)
    calib = Intrinsics(1280, 960, 2 * intr.fx, 2 * intr.fy, 2 * intr.cx + 0.5, 2 * intr.cy + 0.5)
    r = oak.group_to_rgbd(g, calib)
    assert r.depth_raw.shape == (480, 640) and r.intrinsics_source == "calibration"
    np.testing.assert_array_equal(r.depth_raw[::2, ::2], half)
    assert np.allclose([r.intrinsics.fx, r.intrinsics.cx], [intr.fx, intr.cx])
    g["depth"] = oak.depth_to_imgframe(raw, 3.25, 41, shifted)
    g["color"] = oak.color_to_imgframe(fr.color(), "BGR888i", 3.25, 41, intr)
    assert "12.0 px" in oak.group_to_rgbd(g).extra["alignment_warning"]
    g["depth"] = oak.depth_to_imgframe(raw[:, :600].copy(), 3.25, 41)
    with pytest.raises(oak.DeviceError, match="not aligned"):
        oak.group_to_rgbd(g)
    assert oak.dropped_between(None, 5) == 0 and oak.dropped_between(5, 6) == 0 and oak.dropped_between(5, 9) == 3


# --------------------------------------------------------------------------- host-only pipeline


def test_host_pipeline_replays_frames_through_sync_unchanged(kitchen):
    src = kitchen.with_indices(range(0, 60, 10))
    got = list(oak.replay_frames(src, color_type="BGR888i"))
    assert len(got) == len(src)
    for fr, g in zip(src, got):
        np.testing.assert_array_equal(g.color, fr.color())
        raw = fr.depth_raw()
        np.testing.assert_array_equal(g.depth_raw, np.where(raw == 65535, 0, raw))   # 7-Scenes' 65535 is invalid
        np.testing.assert_array_equal(g.depth, fr.depth())
        assert g.timestamp == pytest.approx(fr.timestamp, abs=1e-6)
        assert g.intrinsics == src.intrinsics and g.intrinsics_source == "frame"
    assert [g.sequence for g in got] == list(range(len(src)))
    # NV12, as an OAK-D sends colour: the same frames within chroma subsampling.
    nv = list(oak.replay_frames(src, color_type="NV12"))
    assert all(_psnr(g.color, fr.color()) > 30 for fr, g in zip(src, nv))


LEAVE_EARLY = """
import gc, sys, time
from rgbd_reloc.runtime.device import oak
from rgbd_reloc.runtime.io.frames import open_frames
src = open_frames(sys.argv[1])
cases = [(6, 0.3, "NV12"), (0, 0.3, "BGR888i"), (3, 0.3, "NV12"), (2, 0.05, "BGR888i"), (2, 0.05, "NV12"),
         (4, 0.3, "NV12"), (0, 0.0, "NV12")]
for stop_at, delay, ftype in cases:
    it = oak.replay_frames(src, color_type=ftype)
    for i, fr in enumerate(it):
        time.sleep(delay)          # a consumer slower than the replay: every queue is full
        if i == stop_at:
            break
    it.close()
    del it
    gc.collect()
print("closed all")
"""


def test_leaving_a_replay_early_never_hangs(kitchen):
    # Without draining the queues before and after pipeline.stop(), depthai's pipeline destructor can join
    # a thread blocked on a full queue and never return. It is a race: it hung reloc-run --live --replay
    # --limit 3 and a 12-case loop like this one here, and not every run; this runs the exit path 7 times.
    p = subprocess.run([sys.executable, "-c", LEAVE_EARLY, str(kitchen.root)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0 and "closed all" in p.stdout, p.stderr[-2000:]


def test_a_stream_that_stops_pairing_ends_with_a_message_not_a_hang():
    """Colour arrives but depth never does: Sync pairs nothing, and the reader gives up after its timeout."""
    class ColourOnly(dai.node.ThreadedHostNode):
        def __init__(self):
            super().__init__()
            self.color = self.createOutput()
            self.depth = self.createOutput()

        def run(self):
            for i in range(3):
                self.color.send(oak.color_to_imgframe(np.zeros((48, 64, 3), np.uint8), "BGR888i", i / 30, i))

    p = dai.Pipeline(createImplicitDevice=False)
    src = p.create(ColourOnly)
    sync = p.create(dai.node.Sync)
    sync.setRunOnHost(True)
    src.color.link(sync.inputs["color"])
    src.depth.link(sync.inputs["depth"])
    q = sync.out.createOutputQueue()
    p.start()
    try:
        t0 = time.monotonic()
        with pytest.raises(oak.DeviceError, match=r"no synchronised colour\+depth frames for 1 s"):
            list(oak.iter_groups(q, lambda: False, timeout_s=1.0))
        assert time.monotonic() - t0 < 5
    finally:
        p.stop()


def test_reloc_record_dry_run_writes_a_native_directory(kitchen, tmp_path, capsys):
    from rgbd_reloc.runtime.cli.record import main
    src_dir = tmp_path / "walk"
    src = kitchen.with_indices([0, 1, 2, 3, 4])
    with FrameWriter(src_dir, src.intrinsics) as w:
        for fr in src:
            w.add(fr.color_path, fr.depth(), fr.timestamp)
    out = tmp_path / "rec"
    assert main(["--out", str(out), "--replay", str(src_dir), "--max-frames", "3", "--color-type", "BGR888i"]) == 0
    rec = open_frames(out)
    assert len(rec) == 3 and rec.layout == "native" and rec.depth_scale == 1000
    assert rec.intrinsics == src.intrinsics
    for fr, r in zip(src, rec):
        np.testing.assert_array_equal(r.color(), fr.color())
        np.testing.assert_array_equal(r.depth(), fr.depth())
        assert r.timestamp == pytest.approx(fr.timestamp, abs=1e-6)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["recording"]["source"] == "replay" and meta["recording"]["intrinsics_source"] == "frame"
    assert not list(out.rglob(".*tmp*"))                      # nothing half-written
    # The directory holds frames now: a second recording there is refused, with the folder named,
    # before any camera is looked for.
    assert main(["--out", str(out), "--max-frames", "1"]) == 2
    assert f"{out}: already holds frames" in capsys.readouterr().err
    assert len(open_frames(out)) == 3


@pytest.fixture(scope="module")
def small_map(kitchen, tmp_path_factory) -> Path:
    """A real map of 20 kitchen keyframes (SIFT, thumbnails): about 10 s to build here."""
    from rgbd_reloc.runtime.mapping.build import build_map
    mp = tmp_path_factory.mktemp("oakmap") / "k.map"
    build_map(kitchen.with_indices(range(0, 100, 5)), mp, features="sift", max_features=1000, calib_frames=5)
    return mp


def test_live_loop_localizes_replayed_frames(kitchen, small_map, tmp_path):
    from rgbd_reloc.runtime.device.live import run_live
    mp = small_map
    queries = kitchen.with_indices(range(2, 100, 24))
    qdir = tmp_path / "q"
    with FrameWriter(qdir, queries.intrinsics) as w:
        for fr in queries:
            w.add(fr.color_path, fr.depth(), fr.timestamp)
    out, rec = tmp_path / "live", tmp_path / "rec"
    import io
    printed = io.StringIO()
    rc = run_live(mp, out_dir=out, record_dir=rec, replay=qdir, conf=oak.OakConfig(color_type="NV12"),
                  out=printed, topk=3)
    assert rc == 0
    lines = [json.loads(s) for s in (out / "results.jsonl").read_text().splitlines()]
    assert len(lines) == len(queries) == len(printed.getvalue().splitlines())
    gt = {round(fr.timestamp, 4): fr.pose for fr in queries}
    for r in lines:
        assert r["ok"], r["reason"]
        T_gt = gt[round(r["timestamp"], 4)]
        assert translation_error(np.asarray(r["pose"]), T_gt) < SUCCESS_M
        assert rotation_error_deg(np.asarray(r["pose"]), T_gt) < SUCCESS_DEG
        assert "total" in r["timings_ms"] and len(r["retrieved"]) == 3
    assert len((out / "poses.txt").read_text().splitlines()) == len(lines)
    assert len(open_frames(rec)) == len(queries)
    assert " ok  xyz=(" in printed.getvalue()


# --------------------------------------------------------------------------- no device


def _run(args, timeout=60):
    t0 = time.monotonic()
    p = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
    return p, time.monotonic() - t0


@pytest.mark.skipif(not NO_DEVICE, reason="an OAK device is attached; these tests check the no-device path")
def test_no_device_fails_fast_with_one_clear_message(tmp_path, small_map):
    t0 = time.monotonic()
    with pytest.raises(oak.DeviceError, match="no OAK device found"):
        oak.require_device(timeout=2)
    assert time.monotonic() - t0 < 3.0
    out = tmp_path / "rec"
    p, dt = _run([str(BIN / "reloc-record"), "--out", str(out)])
    assert p.returncode == 2, p.stderr
    assert "reloc-record: error: no OAK device found" in p.stderr
    assert dt < 10.0                                          # a hang guard; the time is measured in docs/oak.md
    assert not out.exists()                                   # nothing created
    p, dt = _run([str(BIN / "reloc-run"), "--live", "--map", str(small_map), "--out", str(tmp_path / "live")])
    assert p.returncode == 2, p.stderr
    assert "no OAK device found" in p.stderr and "Traceback" not in p.stderr
    assert dt < 10.0
    assert not (tmp_path / "live").exists()


@pytest.mark.skipif(not NO_DEVICE, reason="an OAK device is attached; these tests check the no-device path")
def test_run_live_without_device_returns_2_before_loading_the_map(tmp_path, capsys):
    from rgbd_reloc.runtime.device.live import run_live
    t0 = time.monotonic()
    assert run_live(tmp_path / "no.map", out_dir=tmp_path / "out") == 2
    assert time.monotonic() - t0 < 3.0
    assert "no OAK device found" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_bad_options_are_refused(tmp_path, capsys):
    from rgbd_reloc.runtime.cli.record import main
    assert main(["--out", str(tmp_path / "x"), "--width", "650"]) == 2
    assert "multiple of 16" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "x"), "--preset", "SHARPEST"]) == 2
    assert "unknown StereoDepth preset" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_oak_modules_never_import_torch():
    code = ("import sys; sys.modules['torch'] = None\n"
            "import rgbd_reloc.runtime.device.oak, rgbd_reloc.runtime.device.live, rgbd_reloc.runtime.cli.record\n"
            "import depthai\n"
            "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr


def test_ctrl_c_stops_the_recorder_cleanly(kitchen, tmp_path):
    import signal
    out = tmp_path / "rec"
    p = subprocess.Popen([str(BIN / "reloc-record"), "--out", str(out), "--replay", str(kitchen.root),
                          "--replay-fps", "10", "--format", "jpg"], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:                     # wait until some frames are on disk
            csv = out / "frames.csv"
            if csv.is_file() and len(csv.read_text().splitlines()) > 4:
                break
            time.sleep(0.1)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert "stopped by Ctrl-C" in err
    rec = open_frames(out)
    assert 4 <= len(rec) < len(kitchen)
    for fr in rec:                                             # every listed frame is whole
        assert fr.color().shape == (480, 640, 3) and fr.depth_raw().shape == (480, 640)
    assert not list(out.rglob(".*tmp*"))


def test_the_device_pipeline_uses_only_names_this_depthai_has():
    """No device here, and depthai refuses device nodes in a host-only pipeline, so the device path of
    build_rgbd_pipeline cannot run; this checks that every v3 name it calls exists in the installed depthai."""
    for cls, names in [(dai.node.Camera, ["build", "requestOutput"]),
                       (dai.node.StereoDepth, ["setDepthAlign", "inputAlignTo", "depth", "left", "right",
                                               "setDefaultProfilePreset", "setLeftRightCheck"]),
                       (dai.node.ImageAlign, ["input", "inputAlignTo", "outputAligned"]),
                       (dai.node.Sync, ["inputs", "out", "setSyncThreshold", "setRunOnHost"]),
                       (dai.Device, ["getAllAvailableDevices", "readCalibration", "getPlatform", "getDeviceId",
                                     "getProductName", "getPlatformAsString", "close"]),
                       (dai.Pipeline, ["create", "start", "stop"])]:
        missing = [n for n in names if not hasattr(cls, n)]
        assert not missing, (cls, missing)
    assert {"CROP", "STRETCH", "LETTERBOX"} <= set(dai.ImgResizeMode.__members__)
    assert "DEFAULT" in dai.node.StereoDepth.PresetMode.__members__
    with pytest.raises(RuntimeError, match="host only"):
        oak.build_rgbd_pipeline(dai.Pipeline(createImplicitDevice=False), oak.OakConfig())


def test_poses_from_a_robot_trajectory_are_attached_to_a_recording(kitchen, tmp_path):
    from rgbd_reloc.runtime.cli.record import main
    from rgbd_reloc.runtime.core.geometry import inv_se3, quat_from_R, rotvec_to_R, se3, write_tum_trajectory
    src = kitchen.with_indices(range(0, 21))
    rec = tmp_path / "walk"
    with FrameWriter(rec, src.intrinsics) as w:
        for fr in src:
            w.add(fr.color_path, fr.depth(), fr.timestamp)
    # The robot's odometry: the body (x forward, z up) 10 cm behind and 20 cm below the camera, on the
    # Unix clock (1.7e9 s), at 15 Hz (every other frame), so odd frames are interpolated.
    R_bc = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]) @ rotvec_to_R(np.array([0.0, 0.02, 0.0]))
    T_bc = se3(R_bc, np.array([0.10, 0.0, 0.20]))
    t0 = 1.7e9
    gt = [fr.pose for fr in src]       # the reader projects 7-Scenes rotations onto SO(3)
    ts = [t0 + fr.timestamp for fr in src][::2]
    Tb = [T @ inv_se3(T_bc) for T in gt][::2]
    write_tum_trajectory(tmp_path / "odom.txt", ts, Tb)
    q = quat_from_R(T_bc[:3, :3])
    pose7 = " ".join(f"{v:.12f}" for v in [*T_bc[:3, 3], *q])
    assert main(["--out", str(rec), "--poses", str(tmp_path / "odom.txt"), "--poses-offset", str(t0),
                 "--camera-in-body", pose7]) == 0
    got = open_frames(rec)
    assert sum(f.pose is not None for f in got) == 21
    for fr, T, g in zip(src, gt, got):
        exact = fr.index % 2 == 0
        assert translation_error(g.pose, T) < (1e-6 if exact else 0.01)
        assert rotation_error_deg(g.pose, T) < (1e-3 if exact else 1.0)
    # The wrong clock: no frame inside the trajectory, said clearly.
    assert main(["--out", str(rec), "--poses", str(tmp_path / "odom.txt")]) == 2
    assert main(["--out", str(rec), "--poses", str(tmp_path / "missing.txt")]) == 2


def test_a_recorded_video_replays_through_depthai_into_the_converter(kitchen, tmp_path):
    """depthai's own ReplayVideo node runs host-only: a video of kitchen frames comes back as NV12
    ImgFrames, in order, and converts to the frames within the codec's loss."""
    imgs = [kitchen[i].color() for i in range(0, 80, 8)]
    path = tmp_path / "walk.mp4"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (640, 480))
    assert vw.isOpened()
    for im in imgs:
        vw.write(im)
    vw.release()
    p = dai.Pipeline(createImplicitDevice=False)
    rv = p.create(dai.node.ReplayVideo)
    rv.setReplayVideoFile(path)
    rv.setOutFrameType(T.NV12)
    rv.setLoop(False)
    q = rv.out.createOutputQueue(maxSize=len(imgs), blocking=True)
    p.start()
    got = []
    try:
        for g in oak.iter_groups(q, lambda: False, timeout_s=10.0, expected=len(imgs)):
            assert g.getType() == T.NV12
            got.append(oak.imgframe_to_color(g))
    finally:
        p.stop()
    assert len(got) == len(imgs)
    for k, c in enumerate(got):
        scores = [_psnr(c, im) for im in imgs]
        assert int(np.argmax(scores)) == k and scores[k] > 30.0
