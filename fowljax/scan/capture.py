"""The scan stage: capture every view of a specimen to a folder, resumably (thesis 2.1).

:func:`scan_mesh` drives the rig (the virtual scanner on a pty, started here, or a device on
``port``) through the configured viewpoints and writes, in ``out_dir``:

- ``scan.json``: the manifest (device identity, rig calibration, the planned views), written
  first; a re-run checks it, so views of another specimen or rig are never mixed in;
- ``viewNN.ply``: each view as a Stanford range-grid PLY (binary, float64), sensor-frame
  points, written atomically as soon as it has arrived;
- ``scan.conf``: ``bmesh`` lines with the rig's *nominal* poses of the views on disk,
  rewritten after every view.

A re-run keeps the views already on disk and captures only the missing ones. If the line
fails mid-scan (disconnect, timeouts beyond the retries), the error says how many views are
on disk; they stay there for the re-run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np

from ..errors import FowljaxError, FowljaxWarning
from ..io.files import write_bytes_atomic
from ..io.rangefile import (
    RangeFileError,
    read_conf_views,
    read_range_ply,
    write_conf,
    write_range_ply,
)
from ..data.mesh import Mesh
from ..data.rangeimage import RangeImage
from .rig.client import ClientStats, ScannerClient, SerialOptions
from .rig.protocol import (
    Calibration,
    DeviceInfo,
    FrameError,
    ScannerDisconnected,
    ScannerError,
    ScannerTimeout,
)
from .rig.render import turntable_pose
from .rig.virtual import VirtualScanner

__all__ = ["scan_mesh", "read_scan", "ScanResult", "ScanDirectoryError",
           "RecapturedViewWarning", "view_file_name", "CONF_NAME", "MANIFEST_NAME"]

CONF_NAME = "scan.conf"
MANIFEST_NAME = "scan.json"
_MANIFEST_FORMAT = "fowljax-scan"
_MANIFEST_VERSION = 1


class ScanDirectoryError(FowljaxError):
    """The output folder holds a scan of another specimen, rig or view plan."""


class RecapturedViewWarning(FowljaxWarning):
    """A view file on disk could not be read back and is captured again."""


def view_file_name(index: int) -> str:
    """File name of view ``index`` (``view00.ply``)."""
    return f"view{index:02d}.ply"


@dataclasses.dataclass(frozen=True)
class ScanResult:
    """What :func:`scan_mesh` did. Views in view-index order; ``true_poses`` are the poses
    the virtual scanner really used (nominal + turntable error), None for a real device."""

    out_dir: pathlib.Path
    conf_path: pathlib.Path
    indices: tuple[int, ...]
    files: tuple[pathlib.Path, ...]
    azimuths_deg: tuple[float, ...]
    elevations_deg: tuple[float, ...]
    nominal_poses: np.ndarray
    true_poses: np.ndarray | None
    captured: tuple[int, ...]
    kept: tuple[int, ...]
    device: DeviceInfo
    calibration: Calibration
    stats: ClientStats
    seconds: float


def _plan(scan, views) -> list[int]:
    if views is None:
        return list(range(scan.views))
    if isinstance(views, (int, np.integer)):
        if not 1 <= views <= scan.views:
            raise ValueError(f"views = {views}: the rig is configured for 1..{scan.views} "
                             f"views ([scan] view_azimuths_deg)")
        return list(range(int(views)))
    idx = [int(v) for v in views]
    if not idx or len(set(idx)) != len(idx) or min(idx) < 0 or max(idx) >= scan.views:
        raise ValueError(f"views = {views}: need distinct indices in 0..{scan.views - 1}")
    return sorted(idx)


def _manifest(info: DeviceInfo, cal: Calibration, plan, scan) -> dict:
    return {
        "format": _MANIFEST_FORMAT, "version": _MANIFEST_VERSION,
        "device": dataclasses.asdict(info),
        "calibration": {"centre": list(cal.centre), "stand_off": cal.stand_off,
                        "mm_per_unit": cal.mm_per_unit},
        "views": [{"index": k, "file": view_file_name(k),
                   "azimuth_deg": float(scan.view_azimuths_deg[k]),
                   "elevation_deg": float(scan.view_elevations_deg[k])} for k in plan],
    }


def _check_manifest(path: pathlib.Path, new: dict) -> dict:
    """The merged manifest (old views plus new ones), or ScanDirectoryError."""
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
        ok = old.get("format") == _MANIFEST_FORMAT and old.get("version") == _MANIFEST_VERSION
    except (OSError, ValueError, AttributeError) as e:
        raise ScanDirectoryError(f"{path}: unreadable scan manifest ({e})") from None
    if not ok:
        raise ScanDirectoryError(f"{path}: not a {_MANIFEST_FORMAT} v{_MANIFEST_VERSION} "
                                 f"manifest")
    od, nd = old.get("device", {}), new["device"]
    for key in ("width", "height", "model", "protocol_version"):
        if od.get(key) != nd[key]:
            raise ScanDirectoryError(f"{path}: captured with device {key} = {od.get(key)!r}, "
                                     f"this device has {nd[key]!r}; use a fresh directory")
    for key in ("focal_px", "cx", "cy"):
        if not math.isclose(od.get(key, math.nan), nd[key], rel_tol=1e-9, abs_tol=1e-9):
            raise ScanDirectoryError(f"{path}: captured with device {key} = {od.get(key)!r}, "
                                     f"this device has {nd[key]!r}; use a fresh directory")
    oc, nc = old.get("calibration", {}), new["calibration"]
    a = np.array([*oc.get("centre", [np.nan] * 3), oc.get("stand_off", np.nan),
                  oc.get("mm_per_unit", np.nan)], dtype=float)
    b = np.array([*nc["centre"], nc["stand_off"], nc["mm_per_unit"]])
    if not np.allclose(a, b, rtol=1e-9, atol=1e-9 * (1 + abs(b[3]))):
        raise ScanDirectoryError(f"{path}: captured with another rig calibration or specimen "
                                 f"(turntable centre, stand-off, mm per unit {a.tolist()} vs "
                                 f"{b.tolist()}); use a fresh directory")
    views = {v["index"]: v for v in old.get("views", [])}
    for v in new["views"]:
        o = views.get(v["index"])
        if o is not None and (o["file"], o["azimuth_deg"], o["elevation_deg"]) != \
                (v["file"], v["azimuth_deg"], v["elevation_deg"]):
            raise ScanDirectoryError(f"{path}: view {v['index']} was planned at azimuth "
                                     f"{o['azimuth_deg']}, elevation {o['elevation_deg']}; "
                                     f"now {v['azimuth_deg']}, {v['elevation_deg']}")
        views[v["index"]] = v
    return {**new, "views": [views[k] for k in sorted(views)]}


def scan_mesh(mesh: Mesh | None, out_dir: str | os.PathLike, settings, *,
              port: str | None = None, views: int | Sequence[int] | None = None,
              turntable_error_deg: float = 0.0, seed: int | None = None,
              units_mm: float | None = None, serial: SerialOptions = SerialOptions(),
              progress: Callable[[int, int, str], None] | None = None) -> ScanResult:
    """Capture the views of ``mesh`` into ``out_dir`` (see the module docstring).

    ``settings``: a :class:`fowljax.config.Settings` (its ``scan``) or a ``ScanSettings``.
    ``port``: a serial URL of a scanner; None starts the virtual scanner on ``mesh``
    (``turntable_error_deg``, ``seed`` and ``units_mm`` are passed to it; they do not apply
    to a real device, and ``mesh`` may then be None). ``views``: the first ``n`` configured
    viewpoints, or a list of view indices; None for all. ``serial``: how the client waits
    (:class:`~fowljax.scan.rig.client.SerialOptions`). ``progress(done, total,
    file_name)`` after each view.

    Raises :class:`ScanDirectoryError` for a folder of another scan, and the client's
    :class:`ScannerError` (``ScannerDisconnected``, ``ScannerTimeout`` ...) naming how many
    views are on disk when the line fails.
    """
    scan = getattr(settings, "scan", settings)
    plan = _plan(scan, views)
    if port is None and mesh is None:
        raise ValueError("scan_mesh needs a mesh when no port is given")
    if port is not None and turntable_error_deg:
        raise ValueError("turntable_error_deg only applies to the virtual scanner (port=None)")
    out = pathlib.Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ScanDirectoryError(f"{out}: exists and is not a directory")
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    device = None
    if port is None:
        device = VirtualScanner(mesh, scan, units_mm=units_mm,
                                turntable_error_deg=turntable_error_deg, seed=seed).start()
        port = device.port
    done: dict[int, pathlib.Path] = {}
    captured, kept = [], []
    try:
        with ScannerClient(port, timeout=serial.timeout, scan_timeout=serial.scan_timeout,
                           retries=serial.retries) as client:
            try:
                info = client.identify()
                cal = client.calibration()
                manifest = _manifest(info, cal, plan, scan)
                mpath = out / MANIFEST_NAME
                if mpath.exists():
                    manifest = _check_manifest(mpath, manifest)
                elif any(out.glob("view*.ply")) or (out / CONF_NAME).exists():
                    raise ScanDirectoryError(f"{out}: holds view files but no {MANIFEST_NAME};"
                                             f" not a fowljax scan folder, use a fresh one")
                write_bytes_atomic(mpath, (json.dumps(manifest, indent=1) + "\n").encode())
                for k in plan:
                    path = out / view_file_name(k)
                    if path.exists():
                        try:
                            read_range_ply(path)
                            done[k] = path
                            kept.append(k)
                            continue
                        except RangeFileError as e:
                            warnings.warn(f"{path}: unreadable ({e.problem}); capturing it "
                                          f"again", RecapturedViewWarning, stacklevel=2)
                _write_conf(out, done, scan, cal)
                homed = False
                for k in plan:
                    if k in done:
                        continue
                    if not homed:
                        client.home()
                        homed = True
                    view = client.capture(scan.view_azimuths_deg[k], scan.view_elevations_deg[k],
                                          name=view_file_name(k))
                    write_range_ply(out / view_file_name(k), view.image,
                                    fmt="binary_little_endian", precision="double")
                    done[k] = out / view_file_name(k)
                    captured.append(k)
                    _write_conf(out, done, scan, cal)
                    if progress is not None:
                        progress(len(done), len(plan), view_file_name(k))
            except (ScannerDisconnected, ScannerTimeout, FrameError) as e:
                raise type(e)(e.port, f"{e.problem}; scan stopped with {len(done)} of "
                                      f"{len(plan)} views on disk in {out} (kept; run again "
                                      f"to resume)") from e
            except ScannerError as e:
                e.add_note(f"{len(done)} of {len(plan)} views are on disk in {out}")
                raise
            stats = client.stats
    except BaseException:
        # a failure before anything was written (a port that does not open) leaves no folder
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        raise
    finally:
        if device is not None:
            device.stop()
    az = tuple(float(scan.view_azimuths_deg[k]) for k in plan)
    el = tuple(float(scan.view_elevations_deg[k]) for k in plan)
    nominal = np.stack([turntable_pose(a, e, cal.centre, cal.stand_off) for a, e in zip(az, el)])
    true = None
    if device is not None:
        true = np.stack([device.actual_pose(a, e) for a, e in zip(az, el)])
    return ScanResult(out, out / CONF_NAME, tuple(plan), tuple(done[k] for k in plan), az, el,
                      nominal, true, tuple(captured), tuple(kept), info, cal, stats,
                      time.perf_counter() - t0)


def _write_conf(out: pathlib.Path, done: dict, scan, cal: Calibration) -> None:
    if not done:
        return
    ks = sorted(done)
    poses = [turntable_pose(scan.view_azimuths_deg[k], scan.view_elevations_deg[k],
                            cal.centre, cal.stand_off) for k in ks]
    write_conf(out / CONF_NAME, [view_file_name(k) for k in ks], np.stack(poses))


def read_scan(out_dir: str | os.PathLike, conf: str | os.PathLike | None = None
              ) -> list[RangeImage]:
    """The views of a scan folder placed at the poses of ``conf`` (default: its
    ``scan.conf``), each with the perspective ``viewpoint`` its file records."""
    out = pathlib.Path(out_dir)
    return read_conf_views(out / CONF_NAME if conf is None else conf, out)
