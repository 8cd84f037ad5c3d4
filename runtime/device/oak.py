"""Luxonis OAK cameras through depthai v3: frames, calibration, device discovery, the RGB-D pipeline.

The pieces that need no hardware are plain functions on real depthai objects:

- ``imgframe_to_color(frame)``: a colour ``dai.ImgFrame`` (BGR888i/p, RGB888i/p, NV12, NV21, YUV420p,
  GRAY8, ...; any stride and plane layout) -> HxWx3 uint8 BGR.
- ``imgframe_to_depth_raw(frame)`` / ``imgframe_to_depth(frame)``: a RAW16 depth frame (millimetres,
  0 = invalid, as StereoDepth delivers it) -> uint16 / float32 metres with 0 invalid.
- ``load_calibration(path)`` and ``intrinsics_from_calibration(calib, socket, width, height)``: the
  pinhole intrinsics of one camera socket at the output resolution, through ``dai.CalibrationHandler``.
- ``intrinsics_from_imgframe(frame)``: the intrinsics depthai attaches to a frame (``ImgTransformation``).
- ``replay_frames(source)``: a host-only depthai pipeline (no device) that sends a recorded frame
  directory through a ``Sync`` node as ImgFrames and yields what comes out, converted.

With a device: ``require_device(timeout=2)`` fails fast with one clear message when none is attached,
``build_rgbd_pipeline`` wires colour camera + stereo depth aligned to colour + ``Sync``, and
``OakCamera`` runs it and yields ``RgbdFrame``s.

depthai is optional (the ``depthai`` extra): this module imports without it and says how to install
it when something needs it.
"""
from __future__ import annotations

import datetime
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from ..core.camera import Intrinsics
from ..core.errors import DeviceError
from ..core.jsonfile import read_json

INSTALL_HINT = "pip install 'rgbd-reloc[depthai]'  (depthai>=3,<4)"


DEPTH_UNITS_PER_METRE = 1000.0     # StereoDepth's default depth unit is the millimetre


def import_depthai():
    """The depthai module (v3), or an DeviceError saying how to install it."""
    try:
        import depthai as dai
    except ImportError as e:
        raise DeviceError(f"depthai is not installed ({e}); install it with {INSTALL_HINT}") from None
    major = str(getattr(dai, "__version__", "0")).split(".")[0]
    if major != "3":
        raise DeviceError(f"depthai {dai.__version__} is installed, this tool needs the v3 API: {INSTALL_HINT}")
    return dai


def _frame_bytes(frame) -> np.ndarray:
    data = frame.getData()
    return np.asarray(data, dtype=np.uint8).reshape(-1)


def _plane(buf: np.ndarray, offset: int, rows: int, stride: int, row_bytes: int, what: str) -> np.ndarray:
    end = offset + (rows - 1) * stride + row_bytes
    if rows <= 0 or row_bytes <= 0 or stride < row_bytes or end > buf.size:
        raise DeviceError(f"ImgFrame {what}: buffer of {buf.size} bytes too small for {rows} rows of "
                       f"{row_bytes} bytes at stride {stride} from offset {offset}")
    padded = np.zeros(rows * stride, np.uint8)
    avail = min(rows * stride, buf.size - offset)
    padded[:avail] = buf[offset:offset + avail]
    return padded.reshape(rows, stride)[:, :row_bytes]


def _size(frame, what: str) -> tuple[int, int, int]:
    w, h, stride = int(frame.getWidth()), int(frame.getHeight()), int(frame.getStride())
    if w <= 0 or h <= 0:
        raise DeviceError(f"ImgFrame {what}: no size set (width {w}, height {h})")
    return w, h, stride


def imgframe_to_color(frame) -> np.ndarray:
    """A colour ImgFrame -> HxWx3 uint8 BGR (contiguous, a copy), honouring stride and plane offsets."""
    dai = import_depthai()
    T = dai.ImgFrame.Type
    t = frame.getType()
    w, h, stride = _size(frame, f"colour ({t.name})")
    buf = _frame_bytes(frame)
    p1 = int(frame.fb.p1Offset)
    name = f"colour ({t.name} {w}x{h})"
    if t in (T.BGR888i, T.RGB888i):
        img = _plane(buf, p1, h, stride or 3 * w, 3 * w, name).reshape(h, w, 3)
        return np.ascontiguousarray(img if t == T.BGR888i else img[:, :, ::-1])
    if t in (T.BGR888p, T.RGB888p):
        stride = stride or w
        ps1 = int(frame.getPlaneStride(0)) or stride * h
        ps2 = int(frame.getPlaneStride(1)) or stride * h
        planes = [_plane(buf, off, h, stride, w, name) for off in (p1, p1 + ps1, p1 + ps1 + ps2)]
        if t == T.RGB888p:
            planes = planes[::-1]
        return np.ascontiguousarray(np.stack(planes, axis=-1))
    if t in (T.NV12, T.NV21):
        if w % 2 or h % 2:
            raise DeviceError(f"ImgFrame {name}: NV12/NV21 needs an even width and height")
        stride = stride or w
        y = _plane(buf, p1, h, stride, w, name + " Y plane")
        uv = _plane(buf, p1 + (int(frame.getPlaneStride(0)) or stride * h), h // 2, stride, w, name + " UV plane")
        code = cv2.COLOR_YUV2BGR_NV12 if t == T.NV12 else cv2.COLOR_YUV2BGR_NV21
        return cv2.cvtColor(np.ascontiguousarray(np.vstack([y, uv])), code)
    if t == T.YUV420p:
        if w % 2 or h % 2:
            raise DeviceError(f"ImgFrame {name}: YUV420p needs an even width and height")
        stride = stride or w
        ps1 = int(frame.getPlaneStride(0)) or stride * h
        ps2 = int(frame.getPlaneStride(1)) or (stride // 2) * (h // 2)
        y = _plane(buf, p1, h, stride, w, name + " Y plane")
        cstride = max(stride // 2, w // 2)
        u = _plane(buf, p1 + ps1, h // 2, cstride, w // 2, name + " U plane")
        v = _plane(buf, p1 + ps1 + ps2, h // 2, cstride, w // 2, name + " V plane")
        i420 = np.concatenate([y.reshape(-1), u.reshape(-1), v.reshape(-1)]).reshape(h * 3 // 2, w)
        return cv2.cvtColor(np.ascontiguousarray(i420), cv2.COLOR_YUV2BGR_I420)
    if t in (T.GRAY8, T.RAW8, T.YUV400p):
        g = _plane(buf, p1, h, stride or w, w, name)
        return cv2.cvtColor(np.ascontiguousarray(g), cv2.COLOR_GRAY2BGR)
    # Anything else (YUV422i, RGBA8888, float types, ...): depthai's own conversion, checked.
    try:
        img = frame.getCvFrame()
    except Exception as e:  # depthai raises RuntimeError for what it cannot convert
        raise DeviceError(f"ImgFrame {name}: cannot convert this type to BGR ({e})") from None
    img = np.asarray(img)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.dtype != np.uint8 or img.shape != (h, w, 3):
        raise DeviceError(f"ImgFrame {name}: unsupported colour type (converted to {img.dtype} {img.shape})")
    return np.ascontiguousarray(img)


def imgframe_to_depth_raw(frame) -> np.ndarray:
    """A RAW16 depth ImgFrame -> HxW uint16 as the device sent it (millimetres, 0 = invalid)."""
    dai = import_depthai()
    t = frame.getType()
    w, h, stride = _size(frame, f"depth ({t.name})")
    if t != dai.ImgFrame.Type.RAW16:
        raise DeviceError(f"ImgFrame depth: expected RAW16 (uint16 millimetres), got {t.name} {w}x{h}")
    rows = _plane(_frame_bytes(frame), int(frame.fb.p1Offset), h, stride or 2 * w, 2 * w, f"depth (RAW16 {w}x{h})")
    return np.ascontiguousarray(rows).view("<u2").reshape(h, w).astype(np.uint16, copy=True)


def _depth_raw_to_metres(raw: np.ndarray, units_per_metre: float = DEPTH_UNITS_PER_METRE) -> np.ndarray:
    return (np.asarray(raw, dtype=np.float32) / np.float32(units_per_metre)).astype(np.float32)


def imgframe_to_depth(frame, units_per_metre: float = DEPTH_UNITS_PER_METRE) -> np.ndarray:
    """A RAW16 depth ImgFrame -> HxW float32 metres, 0 where invalid."""
    return _depth_raw_to_metres(imgframe_to_depth_raw(frame), units_per_metre)


def imgframe_timestamp(frame, clock: str = "host") -> float:
    """Capture time in seconds: ``host`` = depthai's host-synchronised clock (dai.Clock, the host's
    monotonic clock), ``device`` = the device's own monotonic clock."""
    td = frame.getTimestamp() if clock == "host" else frame.getTimestampDevice()
    return float(td.total_seconds())


def intrinsics_from_imgframe(frame) -> Intrinsics | None:
    """The pinhole intrinsics depthai attached to this frame (its ImgTransformation), or None."""
    tr = frame.getTransformation()
    if not tr.isValid():
        return None
    w, h = tr.getSize()
    K = np.asarray(tr.getIntrinsicMatrix(), dtype=np.float64)
    if w <= 0 or h <= 0 or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        return None
    return Intrinsics(int(w), int(h), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


def color_to_imgframe(color_bgr: np.ndarray, frame_type: str = "BGR888i", timestamp: float = 0.0,
                      sequence: int = 0, intrinsics: Intrinsics | None = None):
    """A BGR image as a depthai ImgFrame of the given type (what a camera would send)."""
    dai = import_depthai()
    f = dai.ImgFrame()
    f.setCvFrame(np.ascontiguousarray(color_bgr), getattr(dai.ImgFrame.Type, frame_type))
    _stamp(f, timestamp, sequence, intrinsics)
    return f


def depth_to_imgframe(depth_raw: np.ndarray, timestamp: float = 0.0, sequence: int = 0,
                      intrinsics: Intrinsics | None = None):
    """A uint16 millimetre depth image as a RAW16 depthai ImgFrame."""
    dai = import_depthai()
    if depth_raw.dtype != np.uint16 or depth_raw.ndim != 2:
        raise DeviceError(f"depth for an ImgFrame must be HxW uint16, got {depth_raw.dtype} {depth_raw.shape}")
    f = dai.ImgFrame()
    f.setCvFrame(np.ascontiguousarray(depth_raw), dai.ImgFrame.Type.RAW16)
    _stamp(f, timestamp, sequence, intrinsics)
    return f


def _stamp(f, timestamp: float, sequence: int, intrinsics: Intrinsics | None) -> None:
    dai = import_depthai()
    td = datetime.timedelta(seconds=float(timestamp))
    f.setTimestamp(td)
    f.setTimestampDevice(td)
    f.setSequenceNum(int(sequence))
    if intrinsics is not None:
        K = intrinsics.K.tolist()
        f.setTransformation(dai.ImgTransformation(intrinsics.width, intrinsics.height, K))


SOCKET_ALIASES = {"rgb": "CAM_A", "color": "CAM_A", "colour": "CAM_A", "left": "CAM_B", "right": "CAM_C"}


def _board_socket(socket):
    """A dai.CameraBoardSocket from itself, its name ('CAM_A') or an alias ('rgb', 'left', 'right')."""
    dai = import_depthai()
    if isinstance(socket, dai.CameraBoardSocket):
        return socket
    name = SOCKET_ALIASES.get(str(socket).lower(), str(socket).upper())
    try:
        return getattr(dai.CameraBoardSocket, name)
    except AttributeError:
        raise DeviceError(f"unknown camera socket {socket!r}; one of CAM_A..CAM_J or rgb/left/right") from None


def load_calibration(path):
    """A dai.CalibrationHandler from a calibration JSON (as ``eepromToJsonFile``/the calibration tool writes)."""
    dai = import_depthai()
    path = Path(path)
    if not path.is_file():
        raise DeviceError(f"{path}: calibration file not found")
    data = read_json(path, DeviceError)
    if not isinstance(data, dict) or "cameraData" not in data:
        raise DeviceError(f"{path}: not a depthai calibration (no 'cameraData')")
    try:
        return dai.CalibrationHandler.fromJson(data)
    except Exception as e:  # depthai's JSON schema errors are RuntimeError/TypeError
        raise DeviceError(f"{path}: depthai cannot read this calibration ({e})") from None


def intrinsics_from_calibration(calib, socket="CAM_A", width: int | None = None, height: int | None = None,
                                source: str = "calibration") -> Intrinsics:
    """Pinhole intrinsics of ``socket`` at ``width`` x ``height`` (default: the calibration resolution).

    ``calib`` is a dai.CalibrationHandler or the path of a calibration JSON. Scaling follows depthai
    (``getCameraIntrinsics`` with keepAspectRatio): focal lengths and principal point are multiplied by
    the scale of the side that keeps the most of the sensor, and an output of another aspect ratio is
    centred on the calibrated image (a 640x480 output of a 1920x1080 calibration is 1/3 scale with
    60 more rows above and below).
    """
    dai = import_depthai()
    if isinstance(calib, (str, Path)):
        source = str(calib)
        calib = load_calibration(calib)
    sock = _board_socket(socket)
    if not calib.hasCameraCalibration(sock):
        raise DeviceError(f"{source}: no intrinsics for camera socket {sock.name}")
    K0, w0, h0 = calib.getDefaultIntrinsics(sock)
    if w0 <= 0 or h0 <= 0:
        raise DeviceError(f"{source}: camera socket {sock.name} has no calibration resolution")
    width = int(w0 if width is None else width)
    height = int(h0 if height is None else height)
    if width <= 0 or height <= 0:
        raise DeviceError(f"output resolution must be positive, got {width}x{height}")
    try:
        K = np.asarray(calib.getCameraIntrinsics(sock, width, height, keepAspectRatio=True), dtype=np.float64)
    except RuntimeError as e:
        raise DeviceError(f"{source}: cannot read intrinsics of socket {sock.name} ({e})") from None
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DeviceError(f"{source}: socket {sock.name} has invalid intrinsics {K.tolist()}")
    return Intrinsics(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


def _list_devices(timeout: float = 2.0) -> list:
    """Available devices (dai.DeviceInfo), asked in a worker thread so that a stuck search cannot hang us."""
    dai = import_depthai()
    box: dict = {}

    def ask():
        try:
            box["devices"] = list(dai.Device.getAllAvailableDevices())
        except Exception as e:  # XLink errors surface as RuntimeError
            box["error"] = e

    th = threading.Thread(target=ask, name="depthai-discovery", daemon=True)
    th.start()
    th.join(timeout)
    if th.is_alive():
        raise DeviceError(f"no OAK device answered within {timeout:g} s (depthai's device search did not "
                       "finish); is the camera plugged in and not used by another program?")
    if "error" in box:
        raise DeviceError(f"depthai cannot search for devices: {box['error']}")
    return box["devices"]


def describe_device(info) -> str:
    state = getattr(info.state, "name", str(info.state))
    proto = getattr(info.protocol, "name", str(info.protocol))
    return f"{info.getDeviceId() or '?'} ({info.name}, {proto}, {state})"


def require_device(timeout: float = 2.0, device_id: str | None = None):
    """The DeviceInfo of an attached OAK (the one named ``device_id`` if given), or one clear DeviceError
    within ``timeout`` seconds. Lists devices first; never opens one, so it never blocks on a boot."""
    t0 = time.monotonic()
    devices = _list_devices(timeout)
    if not devices:
        raise DeviceError(f"no OAK device found (depthai {import_depthai().__version__} lists none after "
                       f"{time.monotonic() - t0:.1f} s): connect the camera (USB3 cable and port; on Linux "
                       "the Luxonis udev rule; in a container pass /dev/bus/usb) and try again")
    if device_id:
        for d in devices:
            if device_id in (d.getDeviceId(), d.name):
                return d
        raise DeviceError(f"OAK device {device_id!r} not found; available: "
                       + ", ".join(describe_device(d) for d in devices))
    return devices[0]


@dataclass(frozen=True)
class OakConfig:
    """What the RGB-D pipeline is asked for (configuration as data)."""
    width: int = 640
    height: int = 480
    fps: float = 15.0
    color_socket: str = "CAM_A"
    left_socket: str = "CAM_B"
    right_socket: str = "CAM_C"
    stereo_size: tuple = (640, 400)     # mono camera output fed to StereoDepth (OV9282: 1280x800 / 2)
    color_type: str | None = None       # None: the device's native output (NV12 on RVC2); or "BGR888i", ...
    undistort: bool = True              # the runtime's pinhole model has no distortion
    preset: str = "DEFAULT"             # dai.node.StereoDepth.PresetMode
    frame_timeout_s: float = 10.0       # no synchronised pair for this long: give up with a message
    queue_size: int = 8                 # host queue; older frames are dropped when full (1: always the newest)

    def check(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.width % 16:
            raise DeviceError(f"--width/--height must be positive and the width a multiple of 16 "
                           f"(StereoDepth alignment), got {self.width}x{self.height}")
        if not 0 < self.fps <= 60:
            raise DeviceError(f"--fps must be in (0, 60], got {self.fps}")
        dai = import_depthai()
        if not hasattr(dai.node.StereoDepth.PresetMode, self.preset):
            raise DeviceError(f"unknown StereoDepth preset {self.preset!r}; one of "
                           + ", ".join(dai.node.StereoDepth.PresetMode.__members__))
        if self.color_type is not None and not hasattr(dai.ImgFrame.Type, self.color_type):
            raise DeviceError(f"unknown colour frame type {self.color_type!r}")


@dataclass
class RgbdFrame:
    """One synchronised colour + depth pair, converted: what the recorder and the live loop consume."""
    sequence: int
    timestamp: float                    # seconds, host-synchronised clock
    timestamp_device: float             # seconds, device clock
    color: np.ndarray                   # HxWx3 uint8 BGR
    depth_raw: np.ndarray               # HxW uint16 millimetres, 0 invalid, registered to colour
    intrinsics: Intrinsics
    intrinsics_source: str = "frame"    # "frame" (ImgTransformation) or "calibration"
    extra: dict = field(default_factory=dict)

    @property
    def depth(self) -> np.ndarray:
        return _depth_raw_to_metres(self.depth_raw)


def group_to_rgbd(group, fallback_intrinsics: Intrinsics | None = None, color_key: str = "color",
                  depth_key: str = "depth") -> RgbdFrame:
    """A Sync output (dai.MessageGroup with a colour and a depth ImgFrame) -> RgbdFrame."""
    names = list(group.getMessageNames())
    if color_key not in names or depth_key not in names:
        raise DeviceError(f"synchronised group holds {names}, expected {color_key!r} and {depth_key!r}")
    cf, df = group[color_key], group[depth_key]
    color = imgframe_to_color(cf)
    raw = imgframe_to_depth_raw(df)
    h, w = color.shape[:2]
    if raw.shape != (h, w):
        if abs(raw.shape[1] / raw.shape[0] - w / h) > 1e-3:
            raise DeviceError(f"depth frame is {raw.shape[1]}x{raw.shape[0]}, colour {w}x{h}: not aligned "
                           "(different aspect ratios)")
        raw = cv2.resize(raw, (w, h), interpolation=cv2.INTER_NEAREST)
    intr = intrinsics_from_imgframe(cf)
    source = "frame"
    if intr is not None and (intr.width, intr.height) != (w, h):
        intr = None
    if intr is None:
        if fallback_intrinsics is None:
            raise DeviceError("colour frame carries no intrinsics and no calibration was given")
        intr = fallback_intrinsics if (fallback_intrinsics.width, fallback_intrinsics.height) == (w, h) \
            else fallback_intrinsics.scaled(w, h)
        source = "calibration"
    out = RgbdFrame(int(cf.getSequenceNum()), imgframe_timestamp(cf, "host"), imgframe_timestamp(cf, "device"),
                    color, raw, intr, source)
    di = intrinsics_from_imgframe(df)
    if di is not None and (di.width, di.height) == (w, h):
        out.extra["depth_intrinsics"] = di
        gap = max(abs(a - b) for a, b in zip((di.fx, di.fy, di.cx, di.cy), (intr.fx, intr.fy, intr.cx, intr.cy)))
        if gap > 1.0:
            out.extra["alignment_warning"] = (f"depth frame's intrinsics differ from colour's by {gap:.1f} px "
                                              f"(depth {di}, colour {intr}): depth may not be aligned to colour")
    return out


def dropped_between(previous: int | None, sequence: int) -> int:
    """Frames the camera numbered between two received ones (dropped on the way)."""
    return 0 if previous is None or sequence <= previous else sequence - previous - 1


def _timedelta(seconds: float):
    return datetime.timedelta(seconds=float(seconds))


def build_rgbd_pipeline(pipeline, conf: OakConfig, platform=None):
    """Wire colour camera + stereo depth aligned to the colour output + Sync into ``pipeline``.

    Returns the host queue of ``dai.MessageGroup``s with "color" and "depth". Depth is aligned by
    linking the colour output to StereoDepth's ``inputAlignTo`` (RVC2, with ``setDepthAlign`` to the
    colour socket) or through an ``ImageAlign`` node (RVC4), so depth comes at the colour resolution.
    """
    dai = import_depthai()
    conf.check()
    cs = _board_socket(conf.color_socket)
    cam = pipeline.create(dai.node.Camera).build(cs)
    kwargs = dict(resizeMode=dai.ImgResizeMode.CROP, fps=float(conf.fps), enableUndistortion=bool(conf.undistort))
    ctype = getattr(dai.ImgFrame.Type, conf.color_type) if conf.color_type else None
    color_out = cam.requestOutput((conf.width, conf.height), ctype, **kwargs)
    left = pipeline.create(dai.node.Camera).build(_board_socket(conf.left_socket))
    right = pipeline.create(dai.node.Camera).build(_board_socket(conf.right_socket))
    stereo = pipeline.create(dai.node.StereoDepth)
    stereo.setDefaultProfilePreset(getattr(dai.node.StereoDepth.PresetMode, conf.preset))
    stereo.setLeftRightCheck(True)
    left.requestOutput(tuple(conf.stereo_size), fps=float(conf.fps)).link(stereo.left)
    right.requestOutput(tuple(conf.stereo_size), fps=float(conf.fps)).link(stereo.right)
    sync = pipeline.create(dai.node.Sync)
    sync.setSyncThreshold(_timedelta(0.5 / conf.fps))
    color_out.link(sync.inputs["color"])
    if platform is not None and platform == dai.Platform.RVC4:
        align = pipeline.create(dai.node.ImageAlign)
        stereo.depth.link(align.input)
        color_out.link(align.inputAlignTo)
        align.outputAligned.link(sync.inputs["depth"])
    else:
        stereo.setDepthAlign(cs)
        color_out.link(stereo.inputAlignTo)
        stereo.depth.link(sync.inputs["depth"])
    return sync.out.createOutputQueue(maxSize=max(1, int(conf.queue_size)), blocking=False)


def iter_groups(queue, stop: Callable[[], bool], timeout_s: float, poll_s: float = 0.25,
                expected: int | None = None) -> Iterator:
    """Messages (Sync's MessageGroups, or ImgFrames) from ``queue`` until ``stop()`` or ``expected`` of them;
    DeviceError after ``timeout_s`` without one. Polls, so a stop request (Ctrl-C) is seen within ``poll_s``."""
    dai = import_depthai()
    n = 0
    last = time.monotonic()
    while not stop() and (expected is None or n < expected):
        try:
            msg = queue.get(_timedelta(poll_s))
        except dai.MessageQueue.QueueException:
            return  # the pipeline closed the queue
        if msg is None:
            if time.monotonic() - last > timeout_s:
                raise DeviceError(f"no synchronised colour+depth frames for {timeout_s:g} s")
            continue
        last = time.monotonic()
        n += 1
        yield msg


class OakCamera:
    """A running OAK RGB-D pipeline::

        with OakCamera(OakConfig(), require_device()) as cam:
            for fr in cam.frames(stop=lambda: done):
                ...
    """

    def __init__(self, conf: OakConfig, device_info=None):
        self.conf = conf
        self.device_info = device_info
        self.device = None
        self.pipeline = None
        self.queue = None
        self.calibration_intrinsics: Intrinsics | None = None
        self.info: dict = {}

    def __enter__(self) -> "OakCamera":
        dai = import_depthai()
        self.conf.check()
        try:
            self.device = dai.Device(self.device_info) if self.device_info is not None else dai.Device()
        except RuntimeError as e:
            raise DeviceError(f"cannot open the OAK device: {e}") from None
        try:
            platform = self.device.getPlatform()
            calib = self.device.readCalibration()
            try:
                self.calibration_intrinsics = intrinsics_from_calibration(
                    calib, self.conf.color_socket, self.conf.width, self.conf.height, source="device calibration")
            except DeviceError:
                self.calibration_intrinsics = None
            self.info = {"device_id": self.device.getDeviceId(), "product": self.device.getProductName(),
                         "platform": self.device.getPlatformAsString(), "depthai": dai.__version__}
            self.pipeline = dai.Pipeline(self.device)
            self.queue = build_rgbd_pipeline(self.pipeline, self.conf, platform)
            self.pipeline.start()
        except Exception:
            self.__exit__(None, None, None)
            raise
        return self

    def frames(self, stop: Callable[[], bool] = lambda: False) -> Iterator[RgbdFrame]:
        for g in iter_groups(self.queue, stop, self.conf.frame_timeout_s):
            yield group_to_rgbd(g, self.calibration_intrinsics)

    def __exit__(self, *exc) -> None:
        if self.pipeline is not None:
            try:
                self.pipeline.stop()
            except RuntimeError:
                pass
        if self.device is not None:
            try:
                self.device.close()
            except RuntimeError:
                pass


def _replay_node_class(dai):
    class FrameReplay(dai.node.ThreadedHostNode):
        """Sends a frame directory's colour and depth as ImgFrames, like a camera (host only)."""

        def __init__(self):
            super().__init__()
            self.color = self.createOutput()
            self.depth = self.createOutput()
            self.frames: list = []
            self.color_type = "BGR888i"
            self.period = 0.0
            self.error: BaseException | None = None
            self.cancelled = False
            self.done = threading.Event()

        def run(self):
            t0 = time.monotonic()
            try:
                for k, fr in enumerate(self.frames):
                    if self.cancelled or not self.mainLoop():
                        return
                    if self.period:
                        time.sleep(max(0.0, t0 + k * self.period - time.monotonic()))
                    intr = fr.intrinsics
                    raw = fr.depth_raw()
                    if fr.depth_scale != DEPTH_UNITS_PER_METRE or fr.invalid_values != (0,):
                        raw = np.clip(np.round(fr.depth() * DEPTH_UNITS_PER_METRE), 0, 65535).astype(np.uint16)
                    self.color.send(color_to_imgframe(fr.color(), self.color_type, fr.timestamp, k, intr))
                    self.depth.send(depth_to_imgframe(raw, fr.timestamp, k, intr))
            except BaseException as e:  # reported by replay_frames, never lost in the node's thread
                self.error = e
            finally:
                self.done.set()

    return FrameReplay


def replay_frames(source, color_type: str = "BGR888i", fps: float | None = None,
                  stop: Callable[[], bool] = lambda: False, timeout_s: float = 10.0) -> Iterator[RgbdFrame]:
    """Replay a frame directory (a FrameSource or its path) through a host-only depthai pipeline.

    A ThreadedHostNode sends each frame as a colour ImgFrame of ``color_type`` and a RAW16 depth
    ImgFrame (millimetres) with the frame's timestamp and intrinsics (ImgTransformation); a host
    ``Sync`` node pairs them; what comes out goes through ``group_to_rgbd``, the very path a device's
    frames take. ``fps`` paces the replay (None: as fast as it goes). No device is needed.
    """
    from ..io.frames import open_frames
    dai = import_depthai()
    src = open_frames(source) if isinstance(source, (str, Path)) else source
    pipeline = dai.Pipeline(createImplicitDevice=False)
    node = pipeline.create(_replay_node_class(dai))
    node.frames = list(src)
    node.color_type = color_type
    node.period = 1.0 / fps if fps else 0.0
    sync = pipeline.create(dai.node.Sync)
    sync.setRunOnHost(True)
    sync.setSyncThreshold(_timedelta(0.005))
    node.color.link(sync.inputs["color"])
    node.depth.link(sync.inputs["depth"])
    for name in ("color", "depth"):
        sync.inputs[name].setBlocking(True)
        sync.inputs[name].setMaxSize(4)
    queue = sync.out.createOutputQueue(maxSize=4, blocking=True)
    pipeline.start()
    try:
        stalled = lambda: node.error is not None or stop()  # noqa: E731
        for g in iter_groups(queue, stalled, timeout_s, expected=len(node.frames)):
            yield group_to_rgbd(g, src.intrinsics)
        if node.error is not None:
            raise DeviceError(f"{src.root}: replay failed: {node.error}") from node.error
    finally:
        _shut_down(pipeline, node, queue)


def _shut_down(pipeline, node, queue, timeout_s: float = 5.0) -> None:
    """Stop a replay pipeline without leaving a thread blocked in send().

    depthai joins the pipeline's threads when the pipeline is destroyed, holding the GIL; a thread that
    is still blocked on a full queue then never ends (seen here when leaving a replay early). So: stop
    the sender, drain until it has returned and Sync has nothing left to push, stop the pipeline, and
    drain once more while its threads wind down.
    """
    dai = import_depthai()
    node.cancelled = True

    def drain() -> bool:
        try:
            return queue.tryGet() is not None
        except dai.MessageQueue.QueueException:  # closed by stop()
            return False

    deadline = time.monotonic() + timeout_s
    quiet_since = None
    while time.monotonic() < deadline:
        if drain():
            quiet_since = None
            continue
        if node.done.is_set():
            quiet_since = quiet_since or time.monotonic()
            if time.monotonic() - quiet_since > 0.2:
                break
        time.sleep(0.005)
    pipeline.stop()
    deadline = time.monotonic() + timeout_s
    while pipeline.isRunning() and time.monotonic() < deadline:
        drain()
        time.sleep(0.01)
    for _ in range(20):
        drain()
        time.sleep(0.005)
