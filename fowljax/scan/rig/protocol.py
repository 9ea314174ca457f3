"""Frames of the fowljax scanner protocol, version 1 (docs/SCANNER.md; thesis 2.1, SPEC 1).

A turntable plus range scanner is driven over a serial line with binary frames::

    offset size  field
    0      2     magic b"FJ"
    2      1     protocol version (1)
    3      1     frame type (FrameType)
    4      2     sequence number, uint16 big-endian
    6      4     payload length n, uint32 big-endian (<= MAX_PAYLOAD)
    10     4     CRC-32 of bytes 0..9 (header check: a corrupted length is caught at once)
    14     n     payload
    14+n   4     CRC-32 of the payload

A reply carries the sequence number of its request; a request resent with the same number
is answered from the device's cache without being executed again, so retries are idempotent.
This module is pure: bytes in, bytes out, typed errors. The serial side is
:mod:`fowljax.scan.rig.client` and :mod:`fowljax.scan.rig.virtual`.
"""

from __future__ import annotations

import dataclasses
import enum
import struct
import zlib

import numpy as np

from ...errors import FowljaxError

__all__ = [
    "PROTOCOL_VERSION", "MAGIC", "HEADER_SIZE", "TRAILER_SIZE", "MAX_PAYLOAD", "FrameType",
    "ErrorCode", "Frame", "REPLY_TO", "encode_frame", "decode_header", "decode_frame",
    "check_payload", "FrameDecoder", "DeviceInfo", "Calibration", "RigState", "ScanInfo", "Chunk",
    "DeviceErrorReply", "encode_image_data", "decode_image_data",
    "ScannerError", "FrameError", "ScannerProtocolError", "UnknownFrameError",
    "UnexpectedReplyError", "ProtocolVersionError", "ScannerTimeout", "ScannerDisconnected",
    "ScannerDeviceError",
]

PROTOCOL_VERSION = 1
MAGIC = b"FJ"
HEADER_SIZE = 14
TRAILER_SIZE = 4
MAX_PAYLOAD = 1 << 20
_HEADER = struct.Struct(">2sBBHI")  # magic, version, type, seq, length (10 bytes)


# --------------------------------------------------------------------------- errors


class ScannerError(FowljaxError):
    """Base of every scanner-rig error. ``port`` names the serial URL (or ``"<bytes>"``)."""

    def __init__(self, port: str | None, problem: str):
        self.port = "<bytes>" if port is None else str(port)
        self.problem = problem
        super().__init__(f"{self.port}: {problem}")


class FrameError(ScannerError):
    """Bytes that are not a valid frame: bad magic, checksum mismatch, bad length,
    truncated. Retryable: the client discards its input and resends the request."""


class ScannerProtocolError(ScannerError):
    """A well-formed frame that breaks the protocol. Not retried."""


class UnknownFrameError(ScannerProtocolError):
    """A frame with a valid checksum but a frame type this protocol version lacks."""

    def __init__(self, port, problem, frame_type: int):
        self.frame_type = frame_type
        super().__init__(port, problem)


class UnexpectedReplyError(ScannerProtocolError):
    """A known frame type that is not a reply to the request sent."""


class ProtocolVersionError(ScannerProtocolError):
    """The peer speaks another protocol version."""


class ScannerTimeout(ScannerError, TimeoutError):
    """No valid reply within the timeout, after every allowed retry."""


class ScannerDisconnected(ScannerError, ConnectionError):
    """The serial line went away (device unplugged, pty closed, port cannot be opened)."""


class ScannerDeviceError(ScannerError):
    """The device answered with an ERROR frame; ``code`` is an :class:`ErrorCode`."""

    def __init__(self, port, problem, code: int):
        self.code = code
        super().__init__(port, problem)


# --------------------------------------------------------------------------- frames


class FrameType(enum.IntEnum):
    """Frame types. Requests have the top bit clear, replies set."""

    IDENTIFY = 0x01   # -> IDENTITY
    CALIBRATE = 0x02  # -> CALIBRATION
    HOME = 0x03       # -> STATE
    ROTATE = 0x04     # f64 azimuth_deg -> STATE
    TILT = 0x05       # f64 elevation_deg -> STATE
    SCAN = 0x06       # -> SCAN_INFO
    READ = 0x07       # u32 scan_id, u32 chunk index -> CHUNK
    IDENTITY = 0x81
    CALIBRATION = 0x82
    STATE = 0x83
    SCAN_INFO = 0x86
    CHUNK = 0x87
    ERROR = 0xFF


REPLY_TO = {
    FrameType.IDENTIFY: FrameType.IDENTITY,
    FrameType.CALIBRATE: FrameType.CALIBRATION,
    FrameType.HOME: FrameType.STATE,
    FrameType.ROTATE: FrameType.STATE,
    FrameType.TILT: FrameType.STATE,
    FrameType.SCAN: FrameType.SCAN_INFO,
    FrameType.READ: FrameType.CHUNK,
}
"""The reply type each request expects (an ERROR reply is always possible)."""


class ErrorCode(enum.IntEnum):
    """Codes of an ERROR reply."""

    BAD_FRAME = 1        # the request frame could not be decoded
    UNKNOWN_COMMAND = 2  # a request type the device does not implement
    BAD_ARGUMENT = 3     # wrong payload size or a value out of range
    NOT_HOMED = 4        # ROTATE, TILT or SCAN before HOME
    NO_SCAN = 5          # READ of a scan id that is not the latest scan
    CHUNK_RANGE = 6      # READ of a chunk index past the end
    INTERNAL = 7         # the device failed (e.g. rendering raised)


@dataclasses.dataclass(frozen=True)
class Frame:
    """One decoded frame."""

    type: int
    seq: int
    payload: bytes = b""


def _crc(data: bytes) -> int:
    return zlib.crc32(data) & 0xFFFFFFFF


def encode_frame(frame_type: int, seq: int, payload: bytes = b"",
                 version: int = PROTOCOL_VERSION) -> bytes:
    """The bytes of one frame (header, header CRC, payload, payload CRC)."""
    if not 0 <= seq <= 0xFFFF:
        raise ValueError(f"sequence number {seq} is not a uint16")
    if not 0 <= int(frame_type) <= 0xFF:
        raise ValueError(f"frame type {frame_type} is not a byte")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds MAX_PAYLOAD = {MAX_PAYLOAD}")
    head = _HEADER.pack(MAGIC, version, int(frame_type), seq, len(payload))
    return b"".join((head, struct.pack(">I", _crc(head)), payload,
                     struct.pack(">I", _crc(payload))))


def decode_header(header: bytes, port: str | None = None, *, allow_unknown: bool = False
                  ) -> tuple[int, int, int]:
    """Check a 14-byte header; returns ``(frame_type, seq, payload_length)``.

    Raises :class:`FrameError` (bad magic, header CRC mismatch, length over MAX_PAYLOAD),
    :class:`ProtocolVersionError`, :class:`UnknownFrameError` (checked in that order; the
    last not with ``allow_unknown``, for a device that answers UNKNOWN_COMMAND).
    """
    if len(header) != HEADER_SIZE:
        raise FrameError(port, f"truncated frame header ({len(header)} of {HEADER_SIZE} bytes)")
    magic, version, ftype, seq, length = _HEADER.unpack_from(header)
    if magic != MAGIC:
        raise FrameError(port, f"bad frame magic {magic!r} (expected {MAGIC!r})")
    (crc,) = struct.unpack_from(">I", header, 10)
    if crc != _crc(header[:10]):
        raise FrameError(port, "frame header checksum mismatch (corrupted frame)")
    if version != PROTOCOL_VERSION:
        raise ProtocolVersionError(
            port, f"frame of protocol version {version}; this host speaks {PROTOCOL_VERSION}")
    if length > MAX_PAYLOAD:
        raise FrameError(port, f"frame payload length {length} exceeds {MAX_PAYLOAD}")
    if not allow_unknown and ftype not in FrameType._value2member_map_:
        raise UnknownFrameError(port, f"frame of unknown type 0x{ftype:02x} (seq {seq})", ftype)
    return ftype, seq, length


def check_payload(payload_and_crc: bytes, length: int, port: str | None = None) -> bytes:
    """The payload, after checking its trailing CRC-32; raises :class:`FrameError`."""
    if len(payload_and_crc) != length + TRAILER_SIZE:
        raise FrameError(port, f"truncated frame payload ({len(payload_and_crc)} of "
                               f"{length + TRAILER_SIZE} bytes)")
    payload = payload_and_crc[:length]
    (crc,) = struct.unpack_from(">I", payload_and_crc, length)
    if crc != _crc(payload):
        raise FrameError(port, "frame payload checksum mismatch (corrupted frame)")
    return payload


def decode_frame(data: bytes, port: str | None = None, *, allow_unknown: bool = False
                 ) -> Frame:
    """Decode exactly one frame from ``data`` (no bytes left over)."""
    ftype, seq, length = decode_header(bytes(data[:HEADER_SIZE]), port,
                                       allow_unknown=allow_unknown)
    total = HEADER_SIZE + length + TRAILER_SIZE
    if len(data) > total:
        raise FrameError(port, f"{len(data) - total} bytes after the end of the frame")
    return Frame(ftype, seq, check_payload(bytes(data[HEADER_SIZE:]), length, port))


class FrameDecoder:
    """Incremental decoder for a byte stream: :meth:`feed` bytes, get complete frames.

    A corrupted frame raises :class:`FrameError` (or a :class:`ScannerProtocolError`) and
    clears the buffer; the caller then drops the rest of that transmission.
    """

    def __init__(self, port: str | None = None, *, allow_unknown: bool = False):
        self.port = port
        self.allow_unknown = allow_unknown
        self._buf = bytearray()

    def clear(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes) -> list[Frame]:
        self._buf += data
        frames = []
        while len(self._buf) >= HEADER_SIZE:
            try:
                ftype, seq, length = decode_header(bytes(self._buf[:HEADER_SIZE]), self.port,
                                                   allow_unknown=self.allow_unknown)
                total = HEADER_SIZE + length + TRAILER_SIZE
                if len(self._buf) < total:
                    break
                payload = check_payload(bytes(self._buf[HEADER_SIZE:total]), length,
                                        self.port)
            except ScannerError:
                self._buf.clear()
                raise
            del self._buf[:total]
            frames.append(Frame(ftype, seq, payload))
        return frames


# --------------------------------------------------------------------------- payloads


def _unpack(fmt: struct.Struct, payload: bytes, what: str, port=None, *, exact=True):
    if len(payload) < fmt.size or (exact and len(payload) != fmt.size):
        raise ScannerProtocolError(port, f"{what} payload of {len(payload)} bytes, "
                                         f"expected {fmt.size}")
    return fmt.unpack_from(payload)


_IDENTITY = struct.Struct(">BIIdddI")
_CALIBRATION = struct.Struct(">ddddd")
_STATE = struct.Struct(">dd?")
_SCAN_INFO = struct.Struct(">IIIddIIIIIB")
_CHUNK_HEAD = struct.Struct(">II")
_ERROR_HEAD = struct.Struct(">H")
ANGLE = struct.Struct(">d")
READ = struct.Struct(">II")


@dataclasses.dataclass(frozen=True)
class DeviceInfo:
    """IDENTITY payload: ``>B I I d d d I`` + model (UTF-8). Pinhole intrinsics: pixel
    (row i, column j) looks along ``((j - cx)/f, (cy - i)/f, -1)`` in the sensor frame."""

    protocol_version: int
    width: int
    height: int
    focal_px: float
    cx: float
    cy: float
    max_chunk: int
    model: str

    def pack(self) -> bytes:
        return _IDENTITY.pack(self.protocol_version, self.width, self.height, self.focal_px,
                              self.cx, self.cy, self.max_chunk) + self.model.encode("utf-8")

    @classmethod
    def unpack(cls, payload: bytes, port=None) -> "DeviceInfo":
        head = _unpack(_IDENTITY, payload, "IDENTITY", port, exact=False)
        return cls(*head, payload[_IDENTITY.size:].decode("utf-8", errors="replace"))


@dataclasses.dataclass(frozen=True)
class Calibration:
    """CALIBRATION payload ``>d d d d d``: the turntable centre in world coordinates (the
    specimen's frame), the stand-off (centre to optical centre) in world units, and the
    rig's millimetres per world unit. Nominal poses follow from it
    (:func:`fowljax.scan.rig.render.turntable_pose`)."""

    centre: tuple[float, float, float]
    stand_off: float
    mm_per_unit: float

    def pack(self) -> bytes:
        return _CALIBRATION.pack(*self.centre, self.stand_off, self.mm_per_unit)

    @classmethod
    def unpack(cls, payload: bytes, port=None) -> "Calibration":
        x, y, z, d, s = _unpack(_CALIBRATION, payload, "CALIBRATION", port)
        return cls((x, y, z), d, s)


@dataclasses.dataclass(frozen=True)
class RigState:
    """STATE payload ``>d d ?``: turntable azimuth, tilt (degrees), homed flag."""

    azimuth_deg: float
    tilt_deg: float
    homed: bool

    def pack(self) -> bytes:
        return _STATE.pack(self.azimuth_deg, self.tilt_deg, self.homed)

    @classmethod
    def unpack(cls, payload: bytes, port=None) -> "RigState":
        return cls(*_unpack(_STATE, payload, "STATE", port))


@dataclasses.dataclass(frozen=True)
class ScanInfo:
    """SCAN_INFO payload ``>I I I d d I I I I I B``: scan id, width, height, azimuth and
    tilt at capture, valid pixel count, image data bytes, chunk size, chunk count,
    CRC-32 of the whole image data, flags (bit 0: intensity present)."""

    scan_id: int
    width: int
    height: int
    azimuth_deg: float
    tilt_deg: float
    n_valid: int
    n_bytes: int
    chunk_size: int
    n_chunks: int
    data_crc: int
    flags: int

    def pack(self) -> bytes:
        return _SCAN_INFO.pack(*dataclasses.astuple(self))

    @classmethod
    def unpack(cls, payload: bytes, port=None) -> "ScanInfo":
        return cls(*_unpack(_SCAN_INFO, payload, "SCAN_INFO", port))


@dataclasses.dataclass(frozen=True)
class Chunk:
    """CHUNK payload ``>I I`` + data: scan id, chunk index, bytes
    ``[index * chunk_size, (index + 1) * chunk_size)`` of the image data."""

    scan_id: int
    index: int
    data: bytes

    def pack(self) -> bytes:
        return _CHUNK_HEAD.pack(self.scan_id, self.index) + self.data

    @classmethod
    def unpack(cls, payload: bytes, port=None) -> "Chunk":
        sid, idx = _unpack(_CHUNK_HEAD, payload, "CHUNK", port, exact=False)
        return cls(sid, idx, payload[_CHUNK_HEAD.size:])


@dataclasses.dataclass(frozen=True)
class DeviceErrorReply:
    """ERROR payload ``>H`` + message (UTF-8)."""

    code: int
    message: str

    def pack(self) -> bytes:
        return _ERROR_HEAD.pack(self.code) + self.message.encode("utf-8")

    @classmethod
    def unpack(cls, payload: bytes, port=None) -> "DeviceErrorReply":
        (code,) = _unpack(_ERROR_HEAD, payload, "ERROR", port, exact=False)
        return cls(code, payload[_ERROR_HEAD.size:].decode("utf-8", errors="replace"))


# --------------------------------------------------------------------------- image data


def encode_image_data(mask: np.ndarray, ranges: np.ndarray,
                      intensity: np.ndarray | None = None) -> bytes:
    """The image data of a scan: the validity mask packed 8 pixels a byte (row-major, most
    significant bit first, ``ceil(H*W/8)`` bytes), then the range of every valid pixel in
    row-major order (float64 little-endian, world units along the pixel's ray), then, if
    given, the intensity of every valid pixel (uint8)."""
    mask = np.asarray(mask, dtype=bool)
    ranges = np.asarray(ranges, dtype=np.float64)
    if ranges.shape != mask.shape:
        raise ValueError(f"ranges {ranges.shape} and mask {mask.shape} differ in shape")
    parts = [np.packbits(mask.ravel()).tobytes(), ranges[mask].astype("<f8").tobytes()]
    if intensity is not None:
        parts.append(np.asarray(intensity, dtype=np.uint8)[mask].tobytes())
    return b"".join(parts)


def decode_image_data(data: bytes, width: int, height: int, *, intensity: bool,
                      port: str | None = None):
    """Inverse of :func:`encode_image_data`: ``(mask (H,W) bool, ranges (H,W) float64 with
    0 where invalid, intensity (H,W) uint8 or None)``. Raises :class:`ScannerProtocolError`
    when the byte count does not match the mask."""
    n_mask = (width * height + 7) // 8
    if len(data) < n_mask:
        raise ScannerProtocolError(port, f"image data of {len(data)} bytes is shorter than "
                                         f"its {n_mask}-byte mask")
    bits = np.unpackbits(np.frombuffer(data[:n_mask], dtype=np.uint8))[:width * height]
    mask = bits.astype(bool).reshape(height, width)
    n = int(mask.sum())
    expected = n_mask + 8 * n + (n if intensity else 0)
    if len(data) != expected:
        raise ScannerProtocolError(port, f"image data of {len(data)} bytes; its mask of {n} "
                                         f"valid pixels needs {expected}")
    ranges = np.zeros((height, width))
    ranges[mask] = np.frombuffer(data[n_mask:n_mask + 8 * n], dtype="<f8")
    inten = None
    if intensity:
        inten = np.zeros((height, width), dtype=np.uint8)
        inten[mask] = np.frombuffer(data[n_mask + 8 * n:], dtype=np.uint8)
    return mask, ranges, inten
