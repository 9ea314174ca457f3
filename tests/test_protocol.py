"""Scanner protocol frames (docs/SCANNER.md): layout against the spec, corruption detection,
streaming decode, payloads, and round trips over pyserial's ``loop://``."""

import struct
import time
import zlib

import numpy as np
import pytest
import serial

from fowljax.errors import FowljaxError
from fowljax.scan.rig import protocol as P
from fowljax.scan.rig.client import ScannerClient, read_frame


def _spec_frame(ftype, seq, payload, version=1):
    """A frame built by hand from the table in docs/SCANNER.md."""
    head = b"FJ" + bytes([version, ftype]) + seq.to_bytes(2, "big") + \
        len(payload).to_bytes(4, "big")
    return head + zlib.crc32(head).to_bytes(4, "big") + payload + \
        zlib.crc32(payload).to_bytes(4, "big")


def test_frame_layout_matches_the_spec():
    payload = struct.pack(">d", 123.5)
    assert P.encode_frame(P.FrameType.ROTATE, 513, payload) == _spec_frame(0x04, 513, payload)
    assert P.encode_frame(P.FrameType.IDENTIFY, 1) == _spec_frame(0x01, 1, b"")
    assert len(P.encode_frame(P.FrameType.IDENTIFY, 1)) == P.HEADER_SIZE + P.TRAILER_SIZE == 18


@pytest.mark.parametrize("ftype", list(P.FrameType))
def test_frame_round_trip(ftype):
    payload = bytes(range(256)) * 3
    frame = P.decode_frame(P.encode_frame(ftype, 65535, payload))
    assert (frame.type, frame.seq, frame.payload) == (ftype, 65535, payload)


def test_every_single_bit_error_is_detected():
    data = P.encode_frame(P.FrameType.CHUNK, 77, b"range data \x00\x01\x02")
    for pos in range(len(data)):
        for bit in (0, 3, 7):
            bad = bytearray(data)
            bad[pos] ^= 1 << bit
            with pytest.raises(P.FrameError):
                P.decode_frame(bytes(bad))


def test_bad_frames_give_typed_errors():
    good = P.encode_frame(P.FrameType.STATE, 5, b"x" * 17)
    with pytest.raises(P.FrameError, match="truncated"):
        P.decode_frame(good[:-1])
    with pytest.raises(P.FrameError, match="truncated frame header"):
        P.decode_frame(good[:9])
    with pytest.raises(P.FrameError, match="after the end"):
        P.decode_frame(good + b"\x00")
    with pytest.raises(P.FrameError, match="magic"):
        P.decode_frame(b"XX" + good[2:])
    # Valid checksums, but an unknown type, another version, an absurd length.
    with pytest.raises(P.UnknownFrameError, match="0x5a") as e:
        P.decode_frame(_spec_frame(0x5A, 9, b"abc"))
    assert e.value.frame_type == 0x5A
    assert P.decode_frame(_spec_frame(0x5A, 9, b"abc"), allow_unknown=True).type == 0x5A
    with pytest.raises(P.ProtocolVersionError, match="version 2"):
        P.decode_frame(_spec_frame(0x01, 9, b"", version=2))
    head = b"FJ\x01\x81\x00\x01" + (P.MAX_PAYLOAD + 1).to_bytes(4, "big")
    with pytest.raises(P.FrameError, match="exceeds"):
        P.decode_header(head + zlib.crc32(head).to_bytes(4, "big"))
    for cls in (P.FrameError, P.UnknownFrameError, P.ScannerTimeout, P.ScannerDisconnected,
                P.ScannerDeviceError, P.UnexpectedReplyError, P.ProtocolVersionError):
        assert issubclass(cls, P.ScannerError) and issubclass(cls, FowljaxError)
    assert issubclass(P.ScannerTimeout, TimeoutError)
    assert issubclass(P.ScannerDisconnected, ConnectionError)


def test_encode_rejects_misuse():
    with pytest.raises(ValueError, match="uint16"):
        P.encode_frame(P.FrameType.HOME, 70000)
    with pytest.raises(ValueError, match="MAX_PAYLOAD"):
        P.encode_frame(P.FrameType.CHUNK, 1, bytes(P.MAX_PAYLOAD + 1))


def test_stream_decoder_reassembles_and_recovers():
    frames = [P.encode_frame(P.FrameType.CHUNK, i, bytes([i]) * (i * 37)) for i in range(1, 6)]
    stream = b"".join(frames)
    rng = np.random.default_rng(1)
    cuts = np.sort(rng.choice(np.arange(1, len(stream)), 40, replace=False))
    dec = P.FrameDecoder()
    got = []
    for part in np.split(np.frombuffer(stream, dtype=np.uint8), cuts):
        got += dec.feed(part.tobytes())
    assert [(f.seq, f.payload) for f in got] == [(i, bytes([i]) * (i * 37)) for i in range(1, 6)]
    bad = bytearray(frames[0])
    bad[20] ^= 0xFF
    with pytest.raises(P.FrameError):
        dec.feed(bytes(bad))
    assert dec.feed(frames[1])[0].seq == 2     # buffer cleared, decoding goes on


def test_payloads_round_trip_and_check_sizes():
    items = [
        P.DeviceInfo(1, 640, 480, 3044.6, 319.5, 239.5, 65536, "VIVID 910 é"),
        P.Calibration((1.5, -2.0, 3.25), 600.0, 1.0),
        P.RigState(45.0, 15.0, True),
        P.ScanInfo(7, 64, 48, 90.0, 60.0, 1000, 9384, 4096, 3, 0xDEADBEEF, 1),
        P.Chunk(7, 2, b"\x00\xff" * 10),
        P.DeviceErrorReply(int(P.ErrorCode.NOT_HOMED), "ROTATE before HOME"),
    ]
    for item in items:
        assert type(item).unpack(item.pack()) == item
    assert P.RigState(1.0, 2.0, False).pack() == struct.pack(">dd?", 1.0, 2.0, False)
    with pytest.raises(P.ScannerProtocolError, match="STATE payload of 3 bytes"):
        P.RigState.unpack(b"abc")
    with pytest.raises(P.ScannerProtocolError, match="SCAN_INFO"):
        P.ScanInfo.unpack(items[3].pack() + b"\x00")


def test_image_data_layout_and_round_trip():
    rng = np.random.default_rng(0)
    mask = rng.random((5, 7)) < 0.4
    ranges = np.where(mask, rng.uniform(100, 200, (5, 7)), 0.0)
    inten = np.where(mask, rng.integers(0, 256, (5, 7)), 0).astype(np.uint8)
    data = P.encode_image_data(mask, ranges, inten)
    n = int(mask.sum())
    # Independent layout: MSB-first mask bits, then float64 LE ranges, then uint8.
    bits = "".join("1" if m else "0" for m in mask.ravel()).ljust(40, "0")
    assert data[:5] == int(bits, 2).to_bytes(5, "big")
    assert data[5:5 + 8 * n] == b"".join(struct.pack("<d", r) for r in ranges[mask])
    assert data[5 + 8 * n:] == bytes(inten[mask])
    m2, r2, i2 = P.decode_image_data(data, 7, 5, intensity=True)
    assert (m2 == mask).all() and (r2 == ranges).all() and (i2 == inten).all()
    with pytest.raises(P.ScannerProtocolError, match="valid pixels needs"):
        P.decode_image_data(data[:-1], 7, 5, intensity=True)
    with pytest.raises(P.ScannerProtocolError, match="shorter than"):
        P.decode_image_data(data[:3], 7, 5, intensity=False)


def test_frames_round_trip_over_loop_url():
    ser = serial.serial_for_url("loop://", timeout=0.5)
    try:
        sent = [P.encode_frame(t, 100 + i, bytes([i]) * (1000 * i))
                for i, t in enumerate([P.FrameType.IDENTITY, P.FrameType.CHUNK,
                                       P.FrameType.ERROR])]
        ser.write(b"".join(sent))
        deadline = time.monotonic() + 2.0
        got = [read_frame(ser, deadline, "loop://") for _ in sent]
        assert [P.encode_frame(f.type, f.seq, f.payload) for f in got] == sent
        t0 = time.monotonic()
        with pytest.raises(P.ScannerTimeout, match="timed out"):
            read_frame(ser, time.monotonic() + 0.1, "loop://")
        assert time.monotonic() - t0 < 1.0
    finally:
        ser.close()


def test_client_over_loop_gets_an_unexpected_reply_and_discards_stale_ones():
    # On loop:// the client reads back its own request: a known type that is no reply.
    with ScannerClient("loop://", timeout=0.2, retries=0) as client:
        with pytest.raises(P.UnexpectedReplyError, match="IDENTIFY to IDENTIFY"):
            client.identify()
    # Preloaded replies: a stale one (previous seq) is skipped, the right one accepted.
    with ScannerClient("loop://", timeout=0.5, retries=0) as client:
        seq = client._seq % 0xFFFF + 1
        info = P.DeviceInfo(1, 64, 48, 80.0, 31.5, 23.5, 4096, "loop device")
        stale = P.encode_frame(P.FrameType.IDENTITY, seq - 1 or 0xFFFF, b"old")
        client._ser.write(stale + P.encode_frame(P.FrameType.IDENTITY, seq, info.pack()))
        assert client.identify() == info
        assert client.stats.stale == 1


def test_client_reports_a_missing_port():
    with pytest.raises(P.ScannerDisconnected, match="cannot open"):
        ScannerClient("/dev/nonexistent-fowljax-port", timeout=0.1)
