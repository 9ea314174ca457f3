"""The virtual scanner on a real pty, the host client's recovery from faults, and the
resumable scan stage (fowljax/scan/rig/virtual.py, client.py, fowljax/scan/capture.py)."""

import dataclasses
import math
import time

import numpy as np
import pytest
import serial
import trimesh
from helpers import surface_distances

from fowljax.config import load_settings
from fowljax.errors import FowljaxError
from fowljax.io.rangefile import read_conf, read_conf_views, read_range_ply
from fowljax.data.mesh import mesh_from_arrays
from fowljax.scan.capture import ScanDirectoryError, read_scan, scan_mesh, view_file_name
from fowljax.scan.rig.client import ScannerClient, SerialOptions, read_frame
from fowljax.scan.rig.protocol import (
    ErrorCode,
    FrameType,
    ScannerDeviceError,
    ScannerDisconnected,
    ScannerError,
    ScannerTimeout,
    UnknownFrameError,
    encode_frame,
    encode_image_data,
)
from fowljax.scan.rig.render import turntable_pose
from fowljax.scan.rig.virtual import Faults, VirtualScanner

SETTINGS = load_settings()
SCAN = dataclasses.replace(SETTINGS.scan, image_width=64, image_height=48)
EXACT = dataclasses.replace(SCAN, depth_noise_mm=0.0)
FAST = dict(timeout=0.5, scan_timeout=3.0, retries=3)


def _mesh(radius=10.0, offset=(3.0, -1.0, 2.0)):
    box = trimesh.creation.box(extents=(1.2 * radius, 0.8 * radius, 0.6 * radius))
    ico = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    verts = np.concatenate([ico.vertices, box.vertices + [radius, 0, 0]]) + offset
    faces = np.concatenate([ico.faces, box.faces + len(ico.vertices)])
    return mesh_from_arrays(verts, faces)


MESH = _mesh()


def _capture(device, az=45.0, el=15.0, **kw):
    with ScannerClient(device.port, **{**FAST, **kw}) as client:
        client.home()
        view = client.capture(az, el, name="v")
        return view, client.stats


def test_commands_round_trip_over_a_pty():
    with VirtualScanner(MESH, SCAN) as dev, ScannerClient(dev.port, **FAST) as client:
        assert dev.port.startswith("/dev/")
        info = client.identify()
        assert (info.width, info.height, info.protocol_version) == (64, 48, 1)
        assert info.focal_px == pytest.approx(32.0 / math.tan(math.radians(6.0)), rel=1e-15)
        cal = client.calibration()
        v = MESH.vertices
        centre = 0.5 * (v.min(0) + v.max(0))
        rho = np.linalg.norm(v - centre, axis=1).max()
        half = math.atan(24.0 / info.focal_px)
        assert np.allclose(cal.centre, centre, rtol=0, atol=1e-12)
        assert cal.stand_off == pytest.approx(rho / math.sin(0.9 * half), rel=1e-12)
        assert cal.mm_per_unit * cal.stand_off == pytest.approx(600.0)
        with pytest.raises(ScannerDeviceError, match="NOT_HOMED") as e:
            client.rotate(10.0)
        assert e.value.code == ErrorCode.NOT_HOMED
        assert client.home().homed
        assert client.rotate(400.0).azimuth_deg == pytest.approx(40.0)
        assert client.tilt(-30.0).tilt_deg == -30.0
        with pytest.raises(ScannerDeviceError, match="BAD_ARGUMENT.*outside"):
            client.tilt(100.0)
        with pytest.raises(ScannerDeviceError, match="NO_SCAN"):
            client.request(FrameType.READ, b"\x00\x00\x00\x09\x00\x00\x00\x00")


def test_device_answers_an_unknown_request_with_an_error_frame():
    with VirtualScanner(MESH, SCAN) as dev:
        ser = serial.serial_for_url(dev.port, timeout=1.0)
        try:
            ser.write(encode_frame(0x30, 12, b"what"))
            reply = read_frame(ser, time.monotonic() + 2.0, dev.port)
        finally:
            ser.close()
    assert (reply.type, reply.seq) == (FrameType.ERROR, 12)
    assert int.from_bytes(reply.payload[:2], "big") == ErrorCode.UNKNOWN_COMMAND


def test_captured_view_equals_the_rendered_one_and_lies_on_the_mesh():
    with VirtualScanner(MESH, EXACT, turntable_error_deg=2.0) as dev:
        view, _ = _capture(dev, 135.0, 60.0)
        ref = dev.render(135.0, 60.0)
        true_pose = dev.actual_pose(135.0, 60.0)
    img = view.image
    assert (img.mask == ref.mask).all() and img.n_points > 500
    assert np.array_equal(img.points, ref.points)           # float64 on the wire
    assert np.array_equal(img.intensity, ref.intensity.astype(float))
    cal_centre = 0.5 * (MESH.vertices.min(0) + MESH.vertices.max(0))
    nominal = turntable_pose(135.0, 60.0, cal_centre, dev.rig.stand_off)
    assert np.allclose(img.pose, nominal, atol=1e-12)
    d_r = true_pose[:3, :3] @ nominal[:3, :3].T
    assert math.degrees(math.acos((np.trace(d_r) - 1) / 2)) == pytest.approx(2.0, rel=1e-9)
    diag = np.linalg.norm(np.ptp(MESH.vertices, axis=0))
    on_true = surface_distances(MESH.vertices, MESH.triangles, img.with_pose(true_pose)
                                .world_points())
    on_nominal = surface_distances(MESH.vertices, MESH.triangles, img.world_points())
    assert on_true.max() < 1e-9 * diag
    assert np.median(on_nominal) > 1e-3 * diag          # the turntable error is real


def test_depth_noise_through_the_rig_has_the_configured_std_in_mm():
    with VirtualScanner(MESH, SCAN) as noisy, VirtualScanner(MESH, SCAN, noise=False) as exact:
        pairs = [(noisy.render(az, 15.0), exact.render(az, 15.0)) for az in (0, 90, 180, 270)]
        mm = noisy.rig.mm_per_unit
    res = np.concatenate([(a.ranges - b.ranges)[a.mask & b.mask] for a, b in pairs]) * mm
    n = res.size
    assert n > 2000
    assert abs(res.std() / SCAN.depth_noise_mm - 1) < 4 / math.sqrt(2 * n)
    assert abs(res.mean()) < 4 * SCAN.depth_noise_mm / math.sqrt(n)


@pytest.mark.parametrize("faults", [
    Faults(drop=[(FrameType.SCAN_INFO, 0)]),
    Faults(corrupt=[(FrameType.SCAN_INFO, 0), (FrameType.CHUNK, 1), (FrameType.CHUNK, 2)],
           seed=4),
    Faults(drop=[(FrameType.STATE, 0)], corrupt=[(FrameType.CHUNK, 0)], seed=1),
], ids=["dropped-scan-reply", "corrupted-frames", "mixed"])
def test_client_retries_timeouts_and_corrupted_frames(faults):
    with VirtualScanner(MESH, SCAN, chunk_size=2000) as clean:
        ref, _ = _capture(clean)
    with VirtualScanner(MESH, SCAN, chunk_size=2000, faults=faults) as dev:
        view, stats = _capture(dev, scan_timeout=0.6)
        assert dev.stats.scans == 1            # a resent SCAN was answered from the cache
        assert dev.stats.cached >= 1
    assert stats.retries >= 1 and stats.retries == stats.timeouts + stats.corrupted
    assert np.array_equal(view.image.points, ref.image.points)
    assert np.array_equal(view.image.mask, ref.image.mask)


def test_random_faults_on_a_flaky_line_are_all_recovered():
    faults = Faults(drop_probability=0.1, corrupt_probability=0.15, seed=7)
    with VirtualScanner(MESH, SCAN, chunk_size=1500, faults=faults) as dev:
        view, stats = _capture(dev, retries=6)
        ref = dev.render(45.0, 15.0)
        assert dev.stats.scans == 1
    assert dev.stats.dropped + dev.stats.corrupted >= 2 and stats.retries >= 2
    assert np.array_equal(view.image.points, ref.points)


def test_timeouts_beyond_the_retries_give_a_clear_error():
    with VirtualScanner(MESH, SCAN, faults=Faults(drop=[3, 4, 5])) as dev:
        with ScannerClient(dev.port, timeout=0.15, retries=2) as client:
            client.identify()
            client.home()
            t0 = time.monotonic()
            client.rotate(10.0)                    # reply 2
            with pytest.raises(ScannerTimeout, match=r"TILT \(seq \d+\) after 3 attempts"):
                client.tilt(10.0)                  # replies 3, 4, 5 dropped
            assert time.monotonic() - t0 < 3.0
            assert client.tilt(10.0).tilt_deg == 10.0     # the line still works


def test_unknown_reply_is_a_clear_error():
    with VirtualScanner(MESH, SCAN, faults=Faults(unknown=[(FrameType.STATE, 1)])) as dev:
        with ScannerClient(dev.port, **FAST) as client:
            client.home()
            with pytest.raises(UnknownFrameError, match="unknown type 0x5a") as e:
                client.rotate(10.0)
    assert e.value.frame_type == 0x5A


def test_disconnect_is_a_clear_error():
    with VirtualScanner(MESH, SCAN, faults=Faults(disconnect=(FrameType.STATE, 1))) as dev:
        with ScannerClient(dev.port, **FAST) as client:
            client.home()
            with pytest.raises(ScannerDisconnected, match="went away"):
                client.rotate(10.0)
            assert dev.disconnected.wait(2.0)
            with pytest.raises(ScannerDisconnected):
                client.home()


# ---------------------------------------------------------------------------- scan stage


def test_scan_writes_range_grid_views_and_nominal_poses(tmp_path):
    res = scan_mesh(MESH, tmp_path / "s", EXACT)
    assert res.captured == tuple(range(11)) and res.kept == ()
    conf = read_conf(res.conf_path)
    assert list(conf.names) == [view_file_name(k) for k in range(11)]
    centre = 0.5 * (MESH.vertices.min(0) + MESH.vertices.max(0))
    for pose, a, e in zip(conf.poses, SCAN.view_azimuths_deg, SCAN.view_elevations_deg):
        assert np.allclose(pose, turntable_pose(a, e, centre, res.calibration.stand_off),
                           atol=1e-6 * res.calibration.stand_off)
    assert np.allclose(res.true_poses, res.nominal_poses)
    views = read_conf_views(res.conf_path)
    placed = read_scan(res.out_dir)
    assert all(np.array_equal(v.viewpoint, [0, 0, 0]) for v in views + placed)
    assert all(np.array_equal(a.world_points(), b.world_points()) for a, b in zip(views, placed))
    pts = np.concatenate([v.world_points() for v in views])
    diag = np.linalg.norm(np.ptp(MESH.vertices, axis=0))
    # The .conf holds 9 significant digits: points are on the surface to that precision.
    assert surface_distances(MESH.vertices, MESH.triangles, pts).max() < 1e-7 * diag
    with VirtualScanner(MESH, EXACT) as dev:
        ref = dev.render(SCAN.view_azimuths_deg[3], SCAN.view_elevations_deg[3])
    assert np.array_equal(read_range_ply(res.files[3]).points, ref.points)


def test_disconnect_mid_scan_keeps_the_views_and_a_rerun_resumes(tmp_path):
    clean = scan_mesh(MESH, tmp_path / "clean", SCAN)
    out = tmp_path / "broken"
    # Dies while sending view 4's chunks (the second of them).
    with VirtualScanner(MESH, SCAN) as dev:
        sizes = [len(encode_image_data(v.mask, v.ranges, v.intensity)) for v in
                 (dev.render(a, e) for a, e in zip(SCAN.view_azimuths_deg[:5],
                                                   SCAN.view_elevations_deg))]
    chunks = [-(-n // 2000) for n in sizes]
    assert chunks[4] >= 2
    faults = Faults(disconnect=(FrameType.CHUNK, sum(chunks[:4]) + 1))
    with VirtualScanner(MESH, SCAN, chunk_size=2000, faults=faults) as dev:
        with pytest.raises(ScannerDisconnected, match="4 of 11 views on disk"):
            scan_mesh(None, out, SCAN, port=dev.port, serial=SerialOptions(**FAST))
    on_disk = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.glob("view*.ply")}
    assert sorted(on_disk) == [view_file_name(k) for k in range(4)]
    assert [n for n in read_conf(out / "scan.conf").names] == sorted(on_disk)
    res = scan_mesh(MESH, out, SCAN)
    assert res.kept == (0, 1, 2, 3) and res.captured == tuple(range(4, 11))
    for name, (data, mtime) in on_disk.items():
        assert (out / name).read_bytes() == data and (out / name).stat().st_mtime_ns == mtime
    for a, b in zip(clean.files, res.files):
        assert a.read_bytes() == b.read_bytes()        # identical to an uninterrupted scan
    assert (out / "scan.conf").read_bytes() == clean.conf_path.read_bytes()
    again = scan_mesh(MESH, out, SCAN)
    assert again.captured == () and again.kept == tuple(range(11))


def test_failures_mid_scan_keep_the_finished_views(tmp_path):
    with VirtualScanner(MESH, SCAN, faults=Faults(drop=range(20, 40))) as dev:
        with pytest.raises(ScannerTimeout, match="views on disk"):
            scan_mesh(None, tmp_path / "t", SCAN, port=dev.port, serial=SerialOptions(**FAST))
    kept = sorted(p.name for p in (tmp_path / "t").glob("view*.ply"))
    assert 1 <= len(kept) < 11
    with VirtualScanner(MESH, SCAN, faults=Faults(unknown=[(FrameType.SCAN_INFO, 2)])) as dev:
        with pytest.raises(UnknownFrameError) as e:
            scan_mesh(None, tmp_path / "u", SCAN, port=dev.port, serial=SerialOptions(**FAST))
    assert "2 of 11 views are on disk" in "".join(e.value.__notes__)
    flaky = Faults(drop_probability=0.05, corrupt_probability=0.1, seed=2)
    with VirtualScanner(MESH, SCAN, faults=flaky, chunk_size=3000) as dev:
        res = scan_mesh(None, tmp_path / "t", SCAN, port=dev.port,
                        serial=SerialOptions(timeout=0.25, scan_timeout=1.0, retries=8))
    assert res.stats.retries > 0 and len(res.kept) == len(kept)
    clean = scan_mesh(MESH, tmp_path / "clean", SCAN)
    for a, b in zip(clean.files, res.files):
        assert a.read_bytes() == b.read_bytes()


def test_scan_folder_of_another_specimen_or_unknown_origin_is_refused(tmp_path):
    scan_mesh(MESH, tmp_path / "a", SCAN, views=2)
    with pytest.raises(ScanDirectoryError, match="another rig calibration or specimen"):
        scan_mesh(_mesh(radius=12.0), tmp_path / "a", SCAN, views=2)
    with pytest.raises(ScanDirectoryError, match="device model"):
        scan_mesh(MESH, tmp_path / "a", SCAN, views=2, seed=99)
    stray = tmp_path / "b"
    stray.mkdir()
    (stray / "view00.ply").write_bytes(b"ply\n")
    with pytest.raises(ScanDirectoryError, match="no scan.json"):
        scan_mesh(MESH, stray, SCAN)
    with pytest.raises(ValueError, match="1..11"):
        scan_mesh(MESH, tmp_path / "c", SCAN, views=12)
    res = scan_mesh(MESH, tmp_path / "d", SCAN, views=[9, 2])
    assert res.indices == (2, 9) and [p.name for p in res.files] == ["view02.ply", "view09.ply"]


def test_unreadable_view_on_disk_is_captured_again(tmp_path):
    res = scan_mesh(MESH, tmp_path, SCAN, views=3)
    good = res.files[1].read_bytes()
    res.files[1].write_bytes(good[: len(good) // 2])
    with pytest.warns(UserWarning, match="capturing it again"):
        again = scan_mesh(MESH, tmp_path, SCAN, views=3)
    assert again.captured == (1,) and res.files[1].read_bytes() == good


def test_scan_from_a_missing_port_is_a_clear_fowljax_error(tmp_path):
    with pytest.raises(ScannerDisconnected, match="nonexistent-scanner: cannot open") as e:
        scan_mesh(None, tmp_path / "x", SCAN, port="/dev/nonexistent-scanner")
    assert isinstance(e.value, FowljaxError) and isinstance(e.value, ScannerError)
    assert not (tmp_path / "x").exists()  # no empty output folder is left
    with pytest.raises(ValueError, match="only applies to the virtual scanner"):
        scan_mesh(None, tmp_path / "x", SCAN, port="loop://", turntable_error_deg=1.0)
