"""Host side of the scanner protocol over pyserial (docs/SCANNER.md; thesis 2.1).

``serial.serial_for_url`` opens the line, so ``loop://``, a pty path (the virtual scanner)
and ``/dev/ttyUSB0`` all work. Every request waits for its reply with a deadline; a timeout
or a corrupted frame is retried (at most ``retries`` times) with the *same* sequence number,
which the device answers from its cache without executing the request again. A vanished
line raises :class:`ScannerDisconnected`; an unknown or unexpected reply, an ERROR reply or
another protocol version raise at once (not retried).
"""

from __future__ import annotations

import dataclasses
import os
import time
import zlib
from typing import NamedTuple

import numpy as np
import serial

from ...data.rangeimage import RangeImage
from .protocol import (
    ANGLE,
    HEADER_SIZE,
    PROTOCOL_VERSION,
    READ,
    REPLY_TO,
    TRAILER_SIZE,
    Calibration,
    Chunk,
    DeviceErrorReply,
    DeviceInfo,
    ErrorCode,
    Frame,
    FrameError,
    FrameType,
    ProtocolVersionError,
    RigState,
    ScanInfo,
    ScannerDeviceError,
    ScannerDisconnected,
    ScannerProtocolError,
    ScannerTimeout,
    UnexpectedReplyError,
    check_payload,
    decode_header,
    decode_image_data,
    encode_frame,
)
from .render import Camera, turntable_pose

__all__ = ["ScannerClient", "SerialOptions", "ClientStats", "CapturedView", "open_port",
           "read_frame"]


class SerialOptions(NamedTuple):
    """How a :class:`ScannerClient` waits on the line: ``timeout`` (s) for a reply,
    ``scan_timeout`` (s) for a capture's reply, ``retries`` of a timed-out or corrupted
    request."""

    timeout: float = 2.0
    scan_timeout: float = 120.0
    retries: int = 3


def open_port(url: str, *, timeout: float, baudrate: int = 115200):
    """``serial.serial_for_url(url)``; a port that cannot be opened is
    :class:`ScannerDisconnected`."""
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout,
                                     write_timeout=max(timeout, 1.0))
    except (serial.SerialException, OSError, ValueError) as e:
        raise ScannerDisconnected(url, f"cannot open the serial port: {e}") from None


def _read_exact(ser, n: int, deadline: float, port: str, what: str) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            got = f" ({len(buf)} of {n} bytes arrived)" if buf else ""
            raise ScannerTimeout(port, f"timed out waiting for {what}{got}")
        try:
            ser.timeout = remaining
            part = ser.read(n - len(buf))
        except serial.SerialTimeoutException as e:
            raise ScannerTimeout(port, f"timed out reading {what}: {e}") from None
        except (serial.SerialException, OSError) as e:
            raise ScannerDisconnected(port, f"the line went away while reading {what}: {e}"
                                      ) from None
        buf += part
    return bytes(buf)


def read_frame(ser, deadline: float, port: str, what: str = "a frame") -> Frame:
    """Read one frame from a pyserial port before ``deadline`` (``time.monotonic``).
    Raises :class:`ScannerTimeout`, :class:`FrameError`, :class:`ScannerDisconnected` or a
    :class:`ScannerProtocolError` (unknown type, other version)."""
    head = _read_exact(ser, HEADER_SIZE, deadline, port, what)
    ftype, seq, length = decode_header(head, port)
    body = _read_exact(ser, length + TRAILER_SIZE, deadline, port, what)
    return Frame(ftype, seq, check_payload(body, length, port))


@dataclasses.dataclass
class ClientStats:
    """Counts of what went wrong and was recovered."""

    requests: int = 0
    retries: int = 0
    timeouts: int = 0
    corrupted: int = 0
    stale: int = 0
    chunks: int = 0


@dataclasses.dataclass(frozen=True)
class CapturedView:
    """One captured view: the range image (sensor-frame points, nominal pose) and the
    device's SCAN_INFO."""

    image: RangeImage
    info: ScanInfo


class ScannerClient:
    """Request/response client of the scanner protocol.

    ``timeout``: seconds to wait for a reply (``scan_timeout`` for SCAN, which renders or
    measures); ``retries``: resends after a timeout or a corrupted frame; ``quiet``: how
    long the line must stay silent when discarding the rest of a corrupted transmission.
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, url: str, *, timeout: float = 2.0, scan_timeout: float = 60.0,
                 retries: int = 3, quiet: float = 0.02, baudrate: int = 115200):
        if timeout <= 0 or scan_timeout <= 0 or retries < 0 or quiet <= 0:
            raise ValueError("timeout, scan_timeout and quiet must be > 0, retries >= 0")
        self.url = str(url)
        self.timeout = float(timeout)
        self.scan_timeout = float(scan_timeout)
        self.retries = int(retries)
        self.quiet = float(quiet)
        self.stats = ClientStats()
        self._seq = int.from_bytes(os.urandom(2), "big") % 0xFFFF + 1
        self._ser = open_port(self.url, timeout=self.timeout, baudrate=baudrate)
        self._info: DeviceInfo | None = None
        self._calibration: Calibration | None = None

    # -- plumbing ------------------------------------------------------------------------

    def close(self) -> None:
        try:
            self._ser.close()
        except (serial.SerialException, OSError):
            pass

    def __enter__(self) -> "ScannerClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _next_seq(self) -> int:
        self._seq = self._seq % 0xFFFF + 1   # 1..65535; 0 is left to the device
        return self._seq

    def _write(self, data: bytes, name: str) -> None:
        try:
            self._ser.write(data)
        except serial.SerialTimeoutException as e:
            raise ScannerTimeout(self.url, f"timed out sending {name}: {e}") from None
        except (serial.SerialException, OSError) as e:
            raise ScannerDisconnected(self.url, f"the line went away while sending {name}: "
                                                f"{e}") from None

    def _drain(self) -> None:
        """Discard input until the line has been quiet for ``quiet`` seconds (bounded)."""
        stop = time.monotonic() + max(2.0 * self.timeout, 0.5)
        try:
            self._ser.reset_input_buffer()
            self._ser.timeout = self.quiet
            while time.monotonic() < stop:
                if not self._ser.read(1 << 16):
                    return
        except (serial.SerialException, OSError) as e:
            raise ScannerDisconnected(self.url, f"the line went away: {e}") from None

    def request(self, ftype: FrameType, payload: bytes = b"", *,
                timeout: float | None = None) -> Frame:
        """Send one request and return its reply frame (retrying as described above).
        An ERROR reply raises :class:`ScannerDeviceError`."""
        ftype = FrameType(ftype)
        name = ftype.name
        seq = self._next_seq()
        frame = encode_frame(ftype, seq, payload)
        expected = REPLY_TO[ftype]
        wait = self.timeout if timeout is None else timeout
        self.stats.requests += 1
        last: Exception | None = None
        attempts = 1 + self.retries
        for attempt in range(attempts):
            if attempt:
                self.stats.retries += 1
            self._write(frame, name)
            deadline = time.monotonic() + wait
            try:
                while True:
                    reply = read_frame(self._ser, deadline, self.url,
                                       f"the reply to {name} (seq {seq})")
                    if reply.seq == seq:
                        break
                    self.stats.stale += 1       # a late reply to an earlier attempt
            except ScannerTimeout as e:
                self.stats.timeouts += 1
                last = e
                continue
            except FrameError as e:
                self.stats.corrupted += 1
                last = e
                self._drain()
                continue
            if reply.type == FrameType.ERROR:
                err = DeviceErrorReply.unpack(reply.payload, self.url)
                code = ErrorCode(err.code).name if err.code in ErrorCode._value2member_map_ \
                    else str(err.code)
                raise ScannerDeviceError(self.url, f"device refused {name}: {code}: "
                                                   f"{err.message}", err.code)
            if reply.type != expected:
                raise UnexpectedReplyError(
                    self.url, f"reply of type {FrameType(reply.type).name} to {name} "
                              f"(seq {seq}); expected {expected.name}")
            return reply
        cls = ScannerTimeout if isinstance(last, ScannerTimeout) else FrameError
        raise cls(self.url, f"no valid reply to {name} (seq {seq}) after {attempts} "
                            f"attempts; last: {last.problem}")

    # -- commands ------------------------------------------------------------------------

    def identify(self) -> DeviceInfo:
        """IDENTIFY: model, protocol version, image size and intrinsics."""
        info = DeviceInfo.unpack(self.request(FrameType.IDENTIFY).payload, self.url)
        if info.protocol_version != PROTOCOL_VERSION:
            raise ProtocolVersionError(
                self.url, f"device {info.model!r} speaks protocol version "
                          f"{info.protocol_version}; this host speaks {PROTOCOL_VERSION}")
        self._info = info
        return info

    def calibration(self) -> Calibration:
        """CALIBRATE: the rig geometry the nominal poses follow from."""
        self._calibration = Calibration.unpack(self.request(FrameType.CALIBRATE).payload,
                                               self.url)
        return self._calibration

    def home(self) -> RigState:
        return RigState.unpack(self.request(FrameType.HOME).payload, self.url)

    def rotate(self, azimuth_deg: float) -> RigState:
        return RigState.unpack(self.request(FrameType.ROTATE, ANGLE.pack(azimuth_deg)).payload,
                               self.url)

    def tilt(self, elevation_deg: float) -> RigState:
        return RigState.unpack(self.request(FrameType.TILT, ANGLE.pack(elevation_deg)).payload,
                               self.url)

    def scan(self) -> ScanInfo:
        """SCAN: measure at the current position (waits up to ``scan_timeout``)."""
        payload = self.request(FrameType.SCAN, timeout=self.scan_timeout).payload
        return ScanInfo.unpack(payload, self.url)

    def read_scan_data(self, info: ScanInfo) -> bytes:
        """Every chunk of a scan's image data, checked against its length and CRC-32."""
        parts = []
        for index in range(info.n_chunks):
            reply = self.request(FrameType.READ, READ.pack(info.scan_id, index))
            chunk = Chunk.unpack(reply.payload, self.url)
            want = min(info.chunk_size, info.n_bytes - index * info.chunk_size)
            if (chunk.scan_id, chunk.index) != (info.scan_id, index) or len(chunk.data) != want:
                raise ScannerProtocolError(
                    self.url, f"CHUNK (scan {chunk.scan_id}, index {chunk.index}, "
                              f"{len(chunk.data)} bytes) does not answer READ (scan "
                              f"{info.scan_id}, index {index}, {want} bytes)")
            parts.append(chunk.data)
            self.stats.chunks += 1
        data = b"".join(parts)
        if len(data) != info.n_bytes or (zlib.crc32(data) & 0xFFFFFFFF) != info.data_crc:
            raise FrameError(self.url, f"scan {info.scan_id}: image data fails its CRC-32")
        return data

    def capture(self, azimuth_deg: float, elevation_deg: float, *, name: str = ""
                ) -> CapturedView:
        """Rotate, tilt, scan and read one view back as a :class:`RangeImage` in the sensor
        frame with the rig's nominal pose (:func:`turntable_pose` of the calibration)."""
        info = self._info or self.identify()
        cal = self._calibration or self.calibration()
        self.rotate(azimuth_deg)
        self.tilt(elevation_deg)
        scan = self.scan()
        if (scan.width, scan.height) != (info.width, info.height):
            raise ScannerProtocolError(self.url, f"scan of {scan.width} x {scan.height} from "
                                                 f"a {info.width} x {info.height} device")
        data = self.read_scan_data(scan)
        mask, ranges, intensity = decode_image_data(data, scan.width, scan.height,
                                                    intensity=bool(scan.flags & 1),
                                                    port=self.url)
        cam = Camera(info.width, info.height, info.focal_px, info.cx, info.cy)
        points = ranges[..., None] * cam.unit_rays()
        pose = turntable_pose(scan.azimuth_deg, scan.tilt_deg, cal.centre, cal.stand_off)
        facts = (("viewpoint", "0 0 0"), ("focal_px", repr(info.focal_px)),
                 ("azimuth_deg", repr(scan.azimuth_deg)), ("tilt_deg", repr(scan.tilt_deg)),
                 ("scanner", info.model.replace(" ", "_")))
        image = RangeImage(points, mask, pose,
                           None if intensity is None else intensity.astype(np.float64),
                           name, np.zeros(3), facts)
        return CapturedView(image, scan)
