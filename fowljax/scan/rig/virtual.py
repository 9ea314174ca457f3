"""The virtual scanner: a turntable plus range scanner on a pseudo-terminal (thesis 2.1).

:class:`VirtualScanner` opens a pty (``os.openpty``), serves the protocol of
:mod:`fowljax.scan.rig.protocol` on the master side in a background thread, and renders
range images of a mesh with :mod:`fowljax.scan.rig.render`. The host opens :attr:`port`
(the slave's path) with :class:`fowljax.scan.rig.client.ScannerClient` as it would a
``/dev/ttyUSB0``.

The device executes each request once: a request resent with the sequence number and bytes
of the last one is answered from the cached reply (so a retried SCAN does not scan again).
A corrupted request is discarded with the rest of its transmission (the host times out and
resends). Scans are deterministic: the noise and the turntable error of a view are drawn
from ``SeedSequence([seed, azimuth, tilt])``, so a view scanned again (a resumed run) is
the same image.

:class:`Faults` injects failures into the replies for tests: drop (the host times out),
corrupt one byte, send an unknown frame type, or close the line (disconnect).
"""

from __future__ import annotations

import dataclasses
import errno
import math
import os
import select
import threading
import time
import tty
import zlib

import numpy as np

from ...data.mesh import Mesh
from .protocol import (
    ANGLE,
    MAX_PAYLOAD,
    PROTOCOL_VERSION,
    READ,
    Calibration,
    Chunk,
    DeviceErrorReply,
    DeviceInfo,
    ErrorCode,
    Frame,
    FrameDecoder,
    FrameType,
    RigState,
    ScanInfo,
    ScannerError,
    encode_frame,
    encode_image_data,
)
from .render import perturbed_pose, render_view, rig_for_mesh, turntable_pose

__all__ = ["VirtualScanner", "Faults", "MODEL"]

MODEL = "fowljax virtual range scanner (VIVID 910-like) + turntable"
_UNKNOWN_TYPE = 0x5A
_TILT_RANGE = (-90.0, 90.0)


def _selector_set(spec) -> frozenset:
    out = set()
    for s in spec or ():
        if isinstance(s, tuple):
            out.add((int(FrameType(s[0])), int(s[1])))
        else:
            out.add(int(s))
    return frozenset(out)


@dataclasses.dataclass(frozen=True)
class Faults:
    """Failures injected into the device's replies.

    Each of ``drop``, ``corrupt``, ``unknown`` is a collection of reply selectors: an int
    ``k`` selects the k-th reply the device sends (0-based, over all replies, resends
    included), a pair ``(FrameType.CHUNK, k)`` the k-th reply of that type.
    ``disconnect``: one selector; instead of that reply the device closes the line.
    ``drop_probability`` / ``corrupt_probability``: independent random faults on every
    reply (``seed``).
    """

    drop: tuple = ()
    corrupt: tuple = ()
    unknown: tuple = ()
    disconnect: int | tuple | None = None
    drop_probability: float = 0.0
    corrupt_probability: float = 0.0
    seed: int = 0

    def __post_init__(self):
        for key in ("drop", "corrupt", "unknown"):
            object.__setattr__(self, key, _selector_set(getattr(self, key)))
        if self.disconnect is not None:
            object.__setattr__(self, "disconnect", next(iter(_selector_set([self.disconnect]))))
        if not (0 <= self.drop_probability <= 1 and 0 <= self.corrupt_probability <= 1):
            raise ValueError("fault probabilities must be in [0, 1]")


@dataclasses.dataclass
class DeviceStats:
    """What the device did (for tests): requests decoded, replies sent, cache hits,
    scans rendered, corrupted requests discarded, faults injected."""

    requests: int = 0
    replies: int = 0
    cached: int = 0
    scans: int = 0
    bad_requests: int = 0
    dropped: int = 0
    corrupted: int = 0
    unknown: int = 0


class _Disconnect(Exception):
    pass


class VirtualScanner:
    """A virtual turntable range scanner serving the protocol on a pty.

    ``mesh``: the specimen (world frame = the mesh's frame). ``scan``: the ``[scan]``
    settings (image size, field of view, window, noise, dropout, seed). ``units_mm`` and
    ``stand_off_mm``: see :func:`fowljax.scan.rig.render.rig_for_mesh`.
    ``turntable_error_deg``: the actual pose of every view is the nominal one turned about
    the turntable centre by a random rotation of exactly this angle (deterministic per
    view). ``chunk_size``: bytes of image data per CHUNK reply. ``noise``: False renders
    without depth noise. Start with :meth:`start` or as a context manager.
    """

    def __init__(self, mesh: Mesh, scan, *, units_mm: float | None = None,
                 stand_off_mm: float | None = None, turntable_error_deg: float = 0.0,
                 seed: int | None = None, faults: Faults | None = None,
                 chunk_size: int = 1 << 16, noise: bool = True):
        if not 1 <= chunk_size <= MAX_PAYLOAD - 8:
            raise ValueError(f"chunk_size must be in 1..{MAX_PAYLOAD - 8}, got {chunk_size}")
        if turntable_error_deg < 0:
            raise ValueError(f"turntable_error_deg = {turntable_error_deg} must be >= 0")
        self.mesh = mesh
        self.settings = scan
        self.rig = rig_for_mesh(mesh.vertices, scan, units_mm=units_mm,
                                stand_off_mm=stand_off_mm)
        self.turntable_error_deg = float(turntable_error_deg)
        self.seed = int(scan.seed if seed is None else seed)
        self.faults = faults or Faults()
        self.chunk_size = int(chunk_size)
        self.noise = bool(noise)
        self.stats = DeviceStats()
        cam = self.rig.camera
        # The model string carries a fingerprint of what shapes the images beyond the
        # geometry (noise, window, dropout, seed, turntable error), so a resumed scan
        # refuses views taken with other settings.
        facts = repr((self.rig.noise_mm, self.rig.window_mm, self.rig.grazing_deg, self.seed,
                      self.turntable_error_deg, self.noise))
        self.info = DeviceInfo(PROTOCOL_VERSION, cam.width, cam.height, cam.focal_px, cam.cx,
                               cam.cy, self.chunk_size,
                               f"{MODEL} [{zlib.crc32(facts.encode()):08x}]")
        self.calibration = Calibration(tuple(float(x) for x in self.rig.centre),
                                       self.rig.stand_off, self.rig.mm_per_unit)
        self._homed = False
        self._azimuth = 0.0
        self._tilt = 0.0
        self._scan_id = 0
        self._scan: tuple[ScanInfo, bytes] | None = None
        self._last: tuple[int, int, bytes, bytes] | None = None  # seq, type, payload, reply
        self._n_type: dict[int, int] = {}
        self._rng = np.random.default_rng(self.faults.seed)
        self._master = self._slave = None
        self._wake_r = self._wake_w = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.port: str | None = None
        self.error: BaseException | None = None
        self.disconnected = threading.Event()

    # -- geometry ------------------------------------------------------------------------

    def _view_rng(self, azimuth_deg: float, tilt_deg: float, purpose: int):
        a = int(round((azimuth_deg % 360.0) * 1e6))
        e = int(round((tilt_deg + 90.0) * 1e6))
        return np.random.default_rng(np.random.SeedSequence([self.seed, a, e, purpose]))

    def nominal_pose(self, azimuth_deg: float, tilt_deg: float) -> np.ndarray:
        """The rig's nominal sensor-to-world pose at this turntable position."""
        return turntable_pose(azimuth_deg, tilt_deg, self.rig.centre, self.rig.stand_off)

    def actual_pose(self, azimuth_deg: float, tilt_deg: float) -> np.ndarray:
        """The pose the device really scans from (nominal + turntable error)."""
        pose = self.nominal_pose(azimuth_deg, tilt_deg)
        if self.turntable_error_deg == 0.0:
            return pose
        return perturbed_pose(pose, self.rig.centre, self.turntable_error_deg,
                              self._view_rng(azimuth_deg, tilt_deg, 2))

    def render(self, azimuth_deg: float, tilt_deg: float):
        """The :class:`RenderedView` a SCAN at this position returns."""
        return render_view(self.mesh.vertices, self.mesh.triangles, self.rig,
                           self.actual_pose(azimuth_deg, tilt_deg),
                           rng=self._view_rng(azimuth_deg, tilt_deg, 1), noise=self.noise)

    # -- lifecycle -----------------------------------------------------------------------

    def start(self) -> "VirtualScanner":
        if self._thread is not None:
            raise RuntimeError("the virtual scanner is already running")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self._wake_r, self._wake_w = os.pipe()
        self.port = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._serve, name=f"virtual-scanner {self.port}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the pty (idempotent)."""
        self._stop.set()
        if self._wake_w is not None:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._close_fds()

    def __enter__(self) -> "VirtualScanner":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _close_fds(self) -> None:
        for name in ("_master", "_slave", "_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd is not None:
                setattr(self, name, None)
                try:
                    os.close(fd)
                except OSError:
                    pass

    # -- serving -------------------------------------------------------------------------

    def _serve(self) -> None:
        decoder = FrameDecoder(self.port, allow_unknown=True)
        try:
            while not self._stop.is_set():
                ready, _, _ = select.select([self._master, self._wake_r], [], [], 0.5)
                if self._wake_r in ready:
                    return
                if not ready:
                    continue
                try:
                    data = os.read(self._master, 1 << 16)
                except BlockingIOError:
                    continue
                except OSError as e:
                    if e.errno == errno.EIO:   # no slave open at the moment
                        time.sleep(0.01)
                        continue
                    raise
                try:
                    frames = decoder.feed(data)
                except ScannerError:
                    self.stats.bad_requests += 1
                    self._discard_input()
                    decoder.clear()
                    continue
                for frame in frames:
                    self._handle(frame)
        except _Disconnect:
            self.disconnected.set()
            self._close_fds()
        except BaseException as e:  # noqa: BLE001 - kept for the test or caller to inspect
            self.error = e
            self._close_fds()

    def _discard_input(self, quiet: float = 0.02) -> None:
        while True:
            ready, _, _ = select.select([self._master], [], [], quiet)
            if not ready:
                return
            try:
                if not os.read(self._master, 1 << 16):
                    return
            except (BlockingIOError, OSError):
                return

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            if self._stop.is_set():
                return
            _, ready, _ = select.select([], [self._master], [], 0.5)
            if not ready:
                continue
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                continue
            view = view[n:]

    def _handle(self, frame: Frame) -> None:
        self.stats.requests += 1
        if self._last is not None and self._last[:3] == (frame.seq, frame.type, frame.payload):
            self.stats.cached += 1
            reply_type, payload = self._last[3]
        else:
            reply_type, payload = self._execute(frame)
            self._last = (frame.seq, frame.type, frame.payload, (reply_type, payload))
        self._send(reply_type, frame.seq, payload)

    def _send(self, reply_type: int, seq: int, payload: bytes) -> None:
        f = self.faults
        n = self.stats.replies
        k = self._n_type.get(reply_type, 0)
        self._n_type[reply_type] = k + 1
        self.stats.replies += 1
        chosen = {n, (reply_type, k)}
        if f.disconnect is not None and f.disconnect in chosen:
            raise _Disconnect()
        if chosen & f.drop or (f.drop_probability and self._rng.random() < f.drop_probability):
            self.stats.dropped += 1
            return
        if chosen & f.unknown:
            self.stats.unknown += 1
            self._write(encode_frame(_UNKNOWN_TYPE, seq, payload))
            return
        data = encode_frame(reply_type, seq, payload)
        if chosen & f.corrupt or (f.corrupt_probability
                                  and self._rng.random() < f.corrupt_probability):
            self.stats.corrupted += 1
            buf = bytearray(data)
            buf[int(self._rng.integers(len(buf)))] ^= 1 << int(self._rng.integers(8))
            data = bytes(buf)
        self._write(data)

    def _error(self, code: ErrorCode, message: str):
        return FrameType.ERROR, DeviceErrorReply(int(code), message).pack()

    def _state(self):
        return FrameType.STATE, RigState(self._azimuth, self._tilt, self._homed).pack()

    def _execute(self, frame: Frame):
        t, p = frame.type, frame.payload
        if t not in FrameType._value2member_map_ or t >= 0x80:
            return self._error(ErrorCode.UNKNOWN_COMMAND, f"no request of type 0x{t:02x}")
        t = FrameType(t)
        fixed = {FrameType.IDENTIFY: 0, FrameType.CALIBRATE: 0, FrameType.HOME: 0,
                 FrameType.SCAN: 0, FrameType.ROTATE: ANGLE.size, FrameType.TILT: ANGLE.size,
                 FrameType.READ: READ.size}
        if len(p) != fixed[t]:
            return self._error(ErrorCode.BAD_ARGUMENT, f"{t.name} takes {fixed[t]} payload "
                                                       f"bytes, got {len(p)}")
        if t == FrameType.IDENTIFY:
            return FrameType.IDENTITY, self.info.pack()
        if t == FrameType.CALIBRATE:
            return FrameType.CALIBRATION, self.calibration.pack()
        if t == FrameType.HOME:
            self._homed, self._azimuth, self._tilt = True, 0.0, 0.0
            return self._state()
        if not self._homed:
            return self._error(ErrorCode.NOT_HOMED, f"{t.name} before HOME")
        if t == FrameType.ROTATE:
            (a,) = ANGLE.unpack(p)
            if not math.isfinite(a):
                return self._error(ErrorCode.BAD_ARGUMENT, f"azimuth {a} is not finite")
            self._azimuth = a % 360.0
            return self._state()
        if t == FrameType.TILT:
            (e,) = ANGLE.unpack(p)
            if not (math.isfinite(e) and _TILT_RANGE[0] <= e <= _TILT_RANGE[1]):
                return self._error(ErrorCode.BAD_ARGUMENT,
                                   f"tilt {e} deg outside {_TILT_RANGE[0]}..{_TILT_RANGE[1]}")
            self._tilt = e
            return self._state()
        if t == FrameType.SCAN:
            try:
                view = self.render(self._azimuth, self._tilt)
            except Exception as e:  # noqa: BLE001 - reported to the host as INTERNAL
                return self._error(ErrorCode.INTERNAL, f"rendering failed: {e}")
            self.stats.scans += 1
            self._scan_id += 1
            data = encode_image_data(view.mask, view.ranges, view.intensity)
            n_chunks = max(1, -(-len(data) // self.chunk_size))
            info = ScanInfo(self._scan_id, view.mask.shape[1], view.mask.shape[0],
                            self._azimuth, self._tilt, int(view.mask.sum()), len(data),
                            self.chunk_size, n_chunks, zlib.crc32(data) & 0xFFFFFFFF, 1)
            self._scan = (info, data)
            return FrameType.SCAN_INFO, info.pack()
        # READ
        sid, index = READ.unpack(p)
        if self._scan is None or self._scan[0].scan_id != sid:
            return self._error(ErrorCode.NO_SCAN, f"scan {sid} is not the latest scan")
        info, data = self._scan
        if index >= info.n_chunks:
            return self._error(ErrorCode.CHUNK_RANGE,
                               f"chunk {index} of a scan with {info.n_chunks} chunks")
        part = data[index * info.chunk_size:(index + 1) * info.chunk_size]
        return FrameType.CHUNK, Chunk(sid, index, part).pack()
