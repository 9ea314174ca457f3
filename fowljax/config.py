"""Typed, validated settings read from ``configs/*.toml``, and where data and configs live.

``configs/thesis.toml`` is the single source of the default values (the thesis's, where it
states them); the dataclasses here give each key its type and its allowed range. A user's
file may set any subset of keys and is merged over the defaults; an unknown section or key,
a wrong type or an out-of-range value is a :class:`~fowljax.errors.ConfigError` that names
the file and the key.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import typing
from pathlib import Path
from typing import Any

from .errors import ConfigError

__all__ = [
    "ScanSettings", "AlignSettings", "MergeSettings", "SectionSettings", "SaiSettings",
    "InverseSettings", "CompareSettings", "RunSettings", "Settings", "load_settings",
    "parse_table", "read_toml", "config_path", "data_dir", "setting",
]

_PACKAGE_DIR = Path(__file__).resolve().parent


def setting(*, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
            choices: tuple | None = None, length: int | None = None) -> Any:
    """A dataclass field with its allowed values: ``lo <= x <= hi`` (``lo < x`` if
    ``lo_open``), one of ``choices``, or a list of ``length`` items (each checked)."""
    return dataclasses.field(metadata=dict(lo=lo, hi=hi, lo_open=lo_open, choices=choices,
                                           length=length))


@dataclasses.dataclass(frozen=True)
class ScanSettings:
    """Virtual range scanner and turntable rig (thesis 2.1; SPEC 1)."""

    views: int = setting(lo=1, hi=64)
    image_width: int = setting(lo=8, hi=8192)
    image_height: int = setting(lo=8, hi=8192)
    view_azimuths_deg: tuple[float, ...] = setting(lo=-360.0, hi=360.0)
    view_elevations_deg: tuple[float, ...] = setting(lo=-90.0, hi=90.0)
    field_of_view_deg: float = setting(lo=1.0, hi=120.0)
    stand_off_mm: float = setting(lo=0.0, lo_open=True)
    working_distance_mm: tuple[float, ...] = setting(lo=0.0, lo_open=True, length=2)
    view_fill: float = setting(lo=0.0, lo_open=True, hi=1.0)
    depth_noise_mm: float = setting(lo=0.0)
    grazing_dropout_deg: float = setting(lo=0.0, hi=90.0)
    turntable_error_deg: float = setting(lo=0.0, hi=45.0)
    seed: int = setting(lo=0)

    def __post_init__(self):
        for key in ("view_azimuths_deg", "view_elevations_deg"):
            if len(getattr(self, key)) != self.views:
                raise ConfigError(f"{key} has {len(getattr(self, key))} items, "
                                  f"one per view is needed (views = {self.views})")
        if self.working_distance_mm[0] >= self.working_distance_mm[1]:
            raise ConfigError("working_distance_mm must be [near, far] with near < far")


@dataclasses.dataclass(frozen=True)
class AlignSettings:
    """ICP and simultaneous multi-view alignment (thesis 2.2)."""

    icp_method: str = setting(choices=("point_to_point", "point_to_plane"))
    icp_max_steps: int = setting(lo=1, hi=10_000)
    icp_tolerance: float = setting(lo=0.0, lo_open=True)
    icp_trim: float = setting(lo=0.0, lo_open=True, hi=1.0)
    multiview_max_steps: int = setting(lo=0, hi=10_000)
    robust_loss: str = setting(choices=("none", "huber", "lorentzian", "tukey"))
    robust_scale_mm: float = setting(lo=0.0, lo_open=True)
    association: str = setting(choices=("auto", "projective", "closest"))
    min_overlap: float = setting(lo=0.0, hi=1.0)
    overlap_source_step: int = setting(lo=1, hi=1024)
    overlap_target_step: int = setting(lo=1, hi=1024)
    residual_distance_mm: float = setting(lo=0.0, lo_open=True)
    closest_distances_mm: tuple[float, ...] = setting(lo=0.0, lo_open=True)
    closest_source_steps: tuple[int, ...] = setting(lo=1, hi=1024)
    closest_target_steps: tuple[int, ...] = setting(lo=1, hi=1024)
    multiview_distance_mm: float = setting(lo=0.0, lo_open=True)
    multiview_source_step: int = setting(lo=1, hi=1024)
    multiview_target_step: int = setting(lo=1, hi=1024)
    block: int = setting(lo=1, hi=65536)
    projective_distances: tuple[float, ...] = setting(lo=0.0, lo_open=True)
    projective_points: tuple[int, ...] = setting(lo=1, hi=10_000_000)
    projective_multiview_distances: tuple[float, ...] = setting(lo=0.0, lo_open=True)
    projective_multiview_points: tuple[int, ...] = setting(lo=1, hi=10_000_000)
    normal_cos: float = setting(lo=-1.0, hi=1.0)
    window: int = setting(lo=0, hi=64)
    step_tolerance_mm: float = setting(lo=0.0)

    def __post_init__(self):
        for a, b in (("closest_distances_mm", "closest_source_steps"),
                     ("closest_distances_mm", "closest_target_steps"),
                     ("projective_distances", "projective_points"),
                     ("projective_multiview_distances", "projective_multiview_points")):
            if len(getattr(self, a)) != len(getattr(self, b)) or not getattr(self, a):
                raise ConfigError(f"{a} and {b} must have the same number of stages (>= 1)")

    @property
    def closest_schedule(self) -> tuple:
        """The closest-point pairwise stages: (distance mm, source step, target step)."""
        return tuple(zip(self.closest_distances_mm, self.closest_source_steps,
                         self.closest_target_steps))

    @property
    def projective_schedule(self) -> tuple:
        """The projective pairwise stages: (distance / scan diagonal, source points)."""
        return tuple(zip(self.projective_distances, self.projective_points))

    @property
    def projective_multiview(self) -> tuple:
        """The projective multi-view stages: (distance / scan diagonal, source points)."""
        return tuple(zip(self.projective_multiview_distances, self.projective_multiview_points))


@dataclasses.dataclass(frozen=True)
class MergeSettings:
    """Signed-distance merging of aligned range images (thesis 2.3)."""

    voxel_size_mm: float = setting(lo=0.0, lo_open=True)
    truncation_voxels: float = setting(lo=1.0)
    behind_voxels: float = setting(lo=0.0)
    min_fragment_fraction: float = setting(lo=0.0, hi=1.0)
    plane_sigma_cells: float = setting(lo=0.0, lo_open=True)
    plane_layer_cells: float = setting(lo=0.0, lo_open=True)
    grazing_cos_min: float = setting(lo=0.0, hi=1.0)
    weight_floor: float = setting(lo=0.0, hi=1.0)


@dataclasses.dataclass(frozen=True)
class SectionSettings:
    """Cross-section analysis (thesis ch. 3; SPEC 2)."""

    plane_rule: str = setting(choices=("pca", "symmetric"))
    nurbs_degree: int = setting(lo=1, hi=10)
    nurbs_control_points: int = setting(lo=4, hi=1000)
    n_heights: int = setting(lo=2, hi=10_000)
    curvature_samples: int = setting(lo=5, hi=10_000)
    n_curvatures: int = setting(lo=1, hi=10_000)
    curvature_offset: int = setting(lo=1, hi=1000)
    jacobi_tolerance: float = setting(lo=0.0, lo_open=True)
    jacobi_max_steps: int = setting(lo=1, hi=1000)
    n_components: int = setting(lo=1, hi=1000)
    linkage: str = setting(choices=("centroid", "upgma", "ward", "nj"))
    bootstrap_replicates: int = setting(lo=0, hi=100_000)
    bootstrap_seed: int = setting(lo=0)
    bootstrap_solver: str = setting(choices=("jacobi", "lapack"))
    beak_direction: tuple[float, ...] = setting()
    dorsal_direction: tuple[float, ...] = setting()
    profile_points: int = setting(lo=10, hi=100_000)
    n_semilandmarks: int = setting(lo=3, hi=10_000)
    symmetry_samples: int = setting(lo=100, hi=1_000_000)
    refine_plane: bool = setting()
    feature_dense_samples: int = setting(lo=100, hi=1_000_000)
    symmetry_queries: int = setting(lo=10, hi=1_000_000)
    symmetry_scan_deg: float = setting(lo=0.1, hi=90.0)
    plane_refine_evaluations: int = setting(lo=1, hi=100_000)
    plane_refine_step_deg: float = setting(lo=0.0, lo_open=True, hi=45.0)
    envelope_stations: int = setting(lo=10, hi=10_000_000)
    procrustes_tolerance: float = setting(lo=0.0, lo_open=True)
    procrustes_max_steps: int = setting(lo=1, hi=100_000)

    def __post_init__(self):
        if len(self.beak_direction) != len(self.dorsal_direction) or len(
                self.beak_direction) not in (0, 3):
            raise ConfigError("[section] beak_direction and dorsal_direction are both [] "
                              "(decide by shape) or both 3-vectors (a known pose)")
        if self.nurbs_control_points <= self.nurbs_degree:
            raise ConfigError(f"nurbs_control_points = {self.nurbs_control_points} "
                              f"must exceed nurbs_degree = {self.nurbs_degree}")
        if self.curvature_samples < self.n_curvatures + 2 * self.curvature_offset:
            raise ConfigError(
                f"[section] curvature_samples = {self.curvature_samples} must be at least "
                f"n_curvatures + 2 x curvature_offset = "
                f"{self.n_curvatures + 2 * self.curvature_offset}")


@dataclasses.dataclass(frozen=True)
class SaiSettings:
    """Deformable 2-simplex mesh fitting for the SAI (thesis 4.3, 4.7; SPEC 3.2-3.4)."""

    dome_level: int = setting(lo=0, hi=6)
    alpha: float = setting(lo=0.0, hi=1.0)
    beta: float = setting(lo=0.0, hi=1.0)
    gamma: float = setting(lo=0.0, hi=1.0)
    damping: float = setting(lo=0.0, hi=1.0)
    spring_constant: float = setting(lo=0.0)
    spring_tangential: bool = setting()
    distance_threshold: float = setting(lo=0.0, lo_open=True)
    max_steps: int = setting(lo=1, hi=1_000_000)
    stop_error: float = setting(lo=0.0)
    stall_tolerance: float = setting(lo=0.0, hi=1.0)
    full_search_every: int = setting(lo=1, hi=1_000_000)
    closest_point: str = setting(choices=("vertex", "triangle"))
    search: str = setting(choices=("exact", "fast"))
    near_rings: int = setting(choices=(1, 2))
    precision: str = setting(choices=("float32", "float64"))
    regularise_steps: int = setting(lo=0, hi=1_000_000)
    regularise_beta: float = setting(lo=0.0, hi=1.0)
    regularise_shape: float = setting(lo=0.0, hi=1.0)
    reverse_samples: int = setting(lo=0, hi=10_000_000)
    reverse_weight: float = setting(lo=0.0, hi=10.0)
    batch_chunk: int = setting(lo=0, hi=4096)


@dataclasses.dataclass(frozen=True)
class InverseSettings:
    """Inverse mapping from simplex angles to shape (thesis 4.3.5; SPEC 3.5)."""

    method: str = setting(choices=("thesis", "least_squares"))
    max_steps: int = setting(lo=1, hi=1_000_000)
    tolerance: float = setting(lo=0.0, lo_open=True)
    stall_tolerance: float = setting(lo=0.0, hi=1.0)
    stall_steps: int = setting(lo=1, hi=1_000_000)
    residual_tolerance: float = setting(lo=0.0, hi=1.0)
    start: str = setting(choices=("dome", "thesis"))
    alpha: float = setting(lo=0.0, lo_open=True, hi=1.0)
    beta: float = setting(lo=0.0, lo_open=True, hi=1.0)
    damping: float = setting(lo=0.0, hi=1.0)
    max_height: float = setting(lo=0.0, lo_open=True)
    cg_steps: int = setting(lo=1, hi=1_000_000)
    metric_weight: float = setting(lo=0.0)
    continuation: int = setting(lo=1, hi=10_000)
    adjoint_cg_steps: int = setting(lo=1, hi=1_000_000)


@dataclasses.dataclass(frozen=True)
class CompareSettings:
    """The comparison of a cohort's SAIs (thesis 4.4, 4.8.2; SPEC 3.6-3.7)."""

    tree: str = setting(choices=("distances", "vectors", "nodes"))
    node_linkage: str = setting(choices=("upgma", "ward", "centroid"))
    node_size: bool = setting()
    vector_reference: str = setting(choices=("medoid", "mean"))
    vector_smoothing: int = setting(lo=0, hi=256)
    match_coarse_level: int = setting(lo=0, hi=6)
    match_coarse_smoothing: int = setting(lo=0, hi=256)
    match_top_k: int = setting(lo=1, hi=100_000)
    match_refine_smoothing: tuple[int, ...] = setting(lo=0, hi=256)
    match_refine_steps: int = setting(lo=0, hi=10_000)
    match_refine_level: int = setting(lo=0, hi=6)
    match_distance_smoothing: int = setting(lo=0, hi=256)
    mean_alignment_steps: int = setting(lo=1, hi=10_000)
    mean_alignment_rtol: float = setting(lo=0.0)
    interpolation_frame: str = setting(choices=("a", "nearer"))


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """How the main job batches its work (``fowljax run``; not method parameters)."""

    sai_batch_size: int = setting(lo=1, hi=4096)


@dataclasses.dataclass(frozen=True)
class Settings:
    """Every method parameter, one section per stage, and the run's batching."""

    scan: ScanSettings
    align: AlignSettings
    merge: MergeSettings
    section: SectionSettings
    sai: SaiSettings
    inverse: InverseSettings
    compare: CompareSettings
    run: RunSettings


def config_path(name: str) -> Path:
    """Path of a shipped config file, e.g. ``config_path("thesis.toml")``.

    Looks in the installed package (``fowljax/configs``, put there by the wheel build) and
    then in the source checkout's top-level ``configs/``.
    """
    for folder in (_PACKAGE_DIR / "configs", _PACKAGE_DIR.parent / "configs"):
        if (folder / name).is_file():
            return folder / name
    raise ConfigError(f"shipped config {name!r} not found in the package or the checkout")


def data_dir() -> Path:
    """Folder of the real data: ``$FOWLJAX_DATA``, else ``../shared/data`` beside the
    repository checkout (or beside the working directory for an installed package)."""
    env = os.environ.get("FOWLJAX_DATA")
    if env:
        return Path(env).expanduser().resolve()
    checkout = _PACKAGE_DIR.parent
    if (checkout / "pyproject.toml").is_file():
        return (checkout / ".." / "shared" / "data").resolve()
    return (Path.cwd() / ".." / "shared" / "data").resolve()


def read_toml(path: str | os.PathLike) -> dict:
    """Parse a TOML file; a missing or malformed file is a ConfigError naming it."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start}: "
                          f"{exc.object[exc.start:exc.start + 1]!r}); TOML files are UTF-8"
                          ) from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a folder, not a config file") from None


# Keys of earlier releases: a file that still uses one is told the new name.
_RENAMED = {"icp_max_iterations": "icp_max_steps", "multiview_iterations": "multiview_max_steps",
            "jacobi_max_sweeps": "jacobi_max_steps"}


def parse_table(cls: type, table: Any, where: str) -> Any:
    """Build dataclass ``cls`` from a TOML table, checking keys, types and ranges.

    ``where`` prefixes every message, e.g. ``"configs/thesis.toml [sai]"``.
    """
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {type(table).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    renamed = [key for key in unknown if _RENAMED.get(key) in fields]
    if renamed:
        raise ConfigError(f"{where}: key {renamed[0]!r} is now called "
                          f"{_RENAMED[renamed[0]]!r}")
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} "
                          f"(known keys: {', '.join(fields)})")
    missing = [name for name in fields if name not in table]
    if missing:
        raise ConfigError(f"{where}: missing key {missing[0]!r}")
    hints = typing.get_type_hints(cls)
    values = {name: _check_value(table[name], hints[name], f.metadata, f"{where} {name}")
              for name, f in fields.items()}
    try:
        return cls(**values)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _check_value(value: Any, kind: Any, meta: typing.Mapping, where: str) -> Any:
    origin = typing.get_origin(kind)
    if origin is tuple:
        item_kind = typing.get_args(kind)[0]
        if not isinstance(value, list):
            raise ConfigError(f"{where} = {value!r}: expected a list of {item_kind.__name__}")
        if meta.get("length") is not None and len(value) != meta["length"]:
            raise ConfigError(f"{where}: expected {meta['length']} items, got {len(value)}")
        return tuple(_check_scalar(v, item_kind, meta, f"{where}[{i}]")
                     for i, v in enumerate(value))
    return _check_scalar(value, kind, meta, where)


def _check_scalar(value: Any, kind: type, meta: typing.Mapping, where: str) -> Any:
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise ConfigError(f"{where} = {value!r}: expected {kind.__name__}, "
                          f"got {type(value).__name__}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{where} = {value!r}: must be one of {', '.join(map(repr, choices))}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value <= lo if meta.get("lo_open") else value < lo):
        bound = f"> {lo}" if meta.get("lo_open") else f">= {lo}"
        raise ConfigError(f"{where} = {value!r}: out of range, must be {bound}")
    if hi is not None and value > hi:
        raise ConfigError(f"{where} = {value!r}: out of range, must be <= {hi}")
    if kind is float and value != value:
        raise ConfigError(f"{where}: NaN is not allowed")
    return value


def _merge(base: dict, update: dict, where: str) -> dict:
    out = dict(base)
    for key, value in update.items():
        if key not in base:
            raise ConfigError(f"{where}: unknown section [{key}] "
                              f"(known sections: {', '.join(base)})")
        if isinstance(base[key], dict) and isinstance(value, dict):
            out[key] = {**base[key], **value}
        else:
            out[key] = value
    return out


def load_settings(path: str | os.PathLike | None = None) -> Settings:
    """Settings from the shipped defaults, with the user's file ``path`` merged over them.

    A user file may set any subset of sections and keys; everything else keeps the
    thesis's default from ``configs/thesis.toml``.
    """
    default_path = config_path("thesis.toml")
    table = read_toml(default_path)
    where = str(default_path)
    if path is not None and Path(path).resolve() != default_path.resolve():
        where = str(path)
        table = _merge(table, read_toml(path), where)
    sections = {f.name: f for f in dataclasses.fields(Settings)}
    unknown = sorted(set(table) - set(sections))
    if unknown:
        raise ConfigError(f"{where}: unknown section [{unknown[0]}]")
    hints = typing.get_type_hints(Settings)
    return Settings(**{name: parse_table(hints[name], table.get(name, {}), f"{where} [{name}]")
                       for name in sections})
