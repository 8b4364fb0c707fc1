"""The pipeline configuration: one frozen dataclass per ``configs/pipeline/*.toml`` section.

These dataclasses are the one place where pipeline defaults live; ``configs/pipeline/
default.toml`` spells them out for users and a test checks that the two agree. Where a kernel
has a parameter object (:class:`~kernels.geometric.reference.GeometricParams`, ...), the section
takes that object's defaults and builds it with :meth:`params`, so a default cannot drift
between the kernel and the pipeline.

A section validates its own values in ``__post_init__`` and raises :class:`ConfigValueError`
naming the key; :mod:`pipeline.config.loader` turns that into a one-line error naming where the
value came from (a file, ``--set``, or a command-line option).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

from kernels.aif import AifParams
from kernels.backends import BACKENDS, BackendSpec
from kernels.focus import FocusParams
from kernels.geometric.reference import GeometricParams
from kernels.mrf.reference import MRFParams
from kernels.registration import RegistrationParams
from kernels.scale_space import BlurBank


class ConfigValueError(ValueError):
    """A value a section refuses; ``key`` is its TOML key."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


def _check(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ConfigValueError(key, message)


def _one_of(value: Any, key: str, choices: tuple[str, ...]) -> None:
    _check(value in choices, key, f"must be one of {', '.join(choices)}, got {value!r}")


def _build(kind: type, section: Any, renamed: dict[str, str] | None = None) -> Any:
    """A kernel's parameter object from the section's fields of the same names.

    The kernel's ``ValueError`` names its field first ("window_radius must be ..."); it is
    reported under the TOML key.
    """
    renamed = renamed or {}
    names = [f.name for f in fields(kind)]
    try:
        return kind(**{n: getattr(section, n) for n in names})
    except ValueError as e:
        message = str(e)
        first = message.split()[0] if message else ""
        key = next((k for k, n in renamed.items() if n == first), first)
        raise ConfigValueError(key if first in names else names[0], message) from None


def key_of(section: type, name: str) -> str:
    """The TOML key of a field (``smoothness`` is ``lambda`` in ``[mrf]``)."""
    for f in fields(section):
        if f.name == name:
            return f.metadata.get("key", name)
    raise KeyError(name)


@dataclass(frozen=True)
class DepthConfig:
    """``[depth]``: which method runs, on what input, on which backend."""

    method: str = "auto"
    input: str = "auto"
    backend: str = "auto"
    device: str | None = None
    threads: int | None = None
    k: int | None = None
    depth_range: tuple[float, float] | None = None
    blur_slope: float | None = None

    INPUTS: ClassVar[tuple[str, ...]] = ("auto", "frames", "registered")

    def __post_init__(self) -> None:
        _one_of(self.input, "input", self.INPUTS)
        _one_of(self.backend, "backend", ("auto", *BACKENDS))
        _check(self.threads is None or self.threads >= 1, "threads", "must be >= 1")
        _check(self.k is None or self.k >= 1, "k", f"must be >= 1, got {self.k}")
        if self.depth_range is not None:  # the manifest's kind checks the rest (its units)
            lo, hi = self.depth_range
            _check(lo < hi, "depth_range", f"inverted range {list(self.depth_range)}: "
                                           "min must be < max")
        _check(self.blur_slope is None or self.blur_slope > 0, "blur_slope", "must be > 0")

    def backend_spec(self) -> BackendSpec:
        """The backend every kernel call of a run gets (``auto`` is resolved when it starts)."""
        return BackendSpec(self.backend, self.device, self.threads)


@dataclass(frozen=True)
class ScheduleConfig:
    """``[schedule]``: how tiles run (Dask)."""

    scheduler: str = "sync"
    workers: int = 1
    local_cluster: int | None = None
    address: str | None = None
    scheduler_file: str | None = None
    retries: int = 3

    SCHEDULERS: ClassVar[tuple[str, ...]] = ("sync", "threads", "processes", "distributed")

    def __post_init__(self) -> None:
        _one_of(self.scheduler, "scheduler", self.SCHEDULERS)
        _check(self.workers >= 1, "workers", f"must be >= 1, got {self.workers}")
        _check(self.local_cluster is None or self.local_cluster >= 1, "local_cluster",
               f"must be >= 1, got {self.local_cluster}")
        _check(self.retries >= 0, "retries", "must be >= 0")
        given = [k for k in ("local_cluster", "address", "scheduler_file") if getattr(self, k)]
        if len(given) > 1:
            raise ConfigValueError(given[1], f"conflicts with {given[0]}")


@dataclass(frozen=True)
class GeometricConfig:
    """``[geometric]``: the Δσ search (§2.2), its blur bank, and what the method keeps."""

    window_radius: int = GeometricParams.window_radius
    shiftable_windows: bool = GeometricParams.shiftable_windows
    window_switch_margin: float = GeometricParams.window_switch_margin
    window_switch_noise: float = GeometricParams.window_switch_noise
    points: int = GeometricParams.points
    epsilon: float = GeometricParams.epsilon
    noise_weight: float = GeometricParams.noise_weight
    precision_scale: float = GeometricParams.precision_scale
    bank_ratio: float = 1.25
    sigma_min: float = 0.5
    truncate: float = 3.5
    keep_intermediates: bool = True

    def __post_init__(self) -> None:
        self.params()
        try:
            self.bank(1.0)
        except ValueError as e:
            key = next((k for k in ("bank_ratio", "sigma_min", "truncate") if k in str(e)),
                       "bank_ratio")
            raise ConfigValueError(key, str(e)) from None

    def params(self) -> GeometricParams:
        return _build(GeometricParams, self)

    def bank(self, reach: float) -> BlurBank:
        """The blur bank covering ``|Δσ| ≤ reach``."""
        return BlurBank.covering(reach, ratio=self.bank_ratio, sigma_min=self.sigma_min,
                                 truncate=self.truncate)


@dataclass(frozen=True)
class MRFConfig:
    """``[mrf]``: the MRF method (§2.1) and how it is tiled."""

    optimizer: str = MRFParams.optimizer
    levels: int = MRFParams.levels
    smoothness: float = field(default=MRFParams.smoothness, metadata={"key": "lambda"})
    truncation: float = MRFParams.truncation
    window_radius: int = MRFParams.window_radius
    edge_scale: float = MRFParams.edge_scale
    scales: int = MRFParams.scales
    iterations: int = MRFParams.iterations
    quench: int = MRFParams.quench
    t_start: float = MRFParams.t_start
    t_end: float = MRFParams.t_end
    t_refine: float = MRFParams.t_refine
    seed: int = MRFParams.seed
    relax: int = MRFParams.relax
    relax_truncation: float = MRFParams.relax_truncation
    noise_weight: float = MRFParams.noise_weight
    precision_scale: float = MRFParams.precision_scale
    whole_image_pixels: int = 1 << 20
    tile_halo: int | str = 96

    def __post_init__(self) -> None:
        self.params()
        _check(self.whole_image_pixels >= 0, "whole_image_pixels", "must be >= 0 (0: always tile)")
        _check(self.tile_halo == "exact" or (isinstance(self.tile_halo, int)
                                              and self.tile_halo >= 0),
               "tile_halo", f'expected "exact" or pixels >= 0, got {self.tile_halo!r}')

    def params(self) -> MRFParams:
        return _build(MRFParams, self, {"lambda": "smoothness"})


@dataclass(frozen=True)
class FusionConfig:
    """``[fusion]``: K-pair fusion (§3, step 2)."""

    bins: int = 32
    min_confidence: float = 0.2

    def __post_init__(self) -> None:
        _check(self.bins >= 2, "bins", f"must be >= 2, got {self.bins}")
        _check(0.0 <= self.min_confidence <= 1.0, "min_confidence", "must be in [0, 1]")


@dataclass(frozen=True)
class CalibrationConfig:
    """``[calibration]``: self-calibration of an uncalibrated stage sweep's blur slope."""

    crop: int = 192
    pair_step: int = 2
    band: float = 4.0
    max_blur: float = 6.0
    max_blur_limit: float = 24.0
    min_confidence: float = 0.1
    max_focus_span: float = 1.0

    def __post_init__(self) -> None:
        _check(self.crop >= 16, "crop", "must be >= 16 px")
        _check(self.pair_step >= 1, "pair_step", "must be >= 1")
        for key in ("band", "max_blur", "max_focus_span"):
            _check(getattr(self, key) > 0, key, "must be > 0")
        _check(self.max_blur_limit >= self.max_blur, "max_blur_limit", "must be >= max_blur")
        _check(0.0 <= self.min_confidence < 1.0, "min_confidence", "must be in [0, 1)")


@dataclass(frozen=True)
class MeshOptions:
    """``[mesh]``: everything ``dfd mesh`` can be told (README "3D surfaces")."""

    mode: str = "delaunay"
    max_triangles: int = 200_000
    step: int = 0
    voxel: float = 0.0
    points: bool = False
    min_confidence: float = 0.25
    outliers: bool = True
    outlier_method: str = "grid"
    outlier_threshold: float = 4.0
    outlier_min_neighbors: int = 2
    outlier_neighbors: int = 8
    outlier_std_ratio: float = 2.0
    outlier_radius: float = 2.12
    smooth: str = "none"
    smooth_size: int = 3
    smooth_sigma: float = 1.0
    max_slope_deg: float = 80.0
    jump_ratio: float = 5.0
    max_jump: float = 0.0
    max_gap: float = 2.0
    lateral_scale: float = 0.0
    z_scale: float = 0.0
    z_sign: int = 1
    poisson_depth: int = 9
    density_quantile: float = 0.05
    preview_width: int = 1280
    preview_height: int = 960
    preview_azimuth: float = 30.0
    preview_elevation: float = 35.0
    z_exaggeration: float | str = "auto"

    MODES: ClassVar[tuple[str, ...]] = ("delaunay", "grid", "ball-pivot", "poisson")
    SMOOTHING: ClassVar[tuple[str, ...]] = ("none", "median", "gaussian")
    OUTLIER_METHODS: ClassVar[tuple[str, ...]] = ("grid", "points")

    def __post_init__(self) -> None:
        _one_of(self.mode, "mode", self.MODES)
        _one_of(self.smooth, "smooth", self.SMOOTHING)
        _check(self.smooth != "median" or (self.smooth_size >= 1 and self.smooth_size % 2),
               "smooth_size", "must be an odd number >= 1")
        _check(0.0 <= self.min_confidence <= 1.0, "min_confidence", "must be in [0, 1]")
        for key in ("max_triangles", "step", "voxel", "lateral_scale", "z_scale", "max_jump",
                    "smooth_sigma", "max_gap", "jump_ratio"):
            _check(getattr(self, key) >= 0, key, "must be >= 0 (0: not set)")
        _check(0.0 <= self.max_slope_deg < 90.0, "max_slope_deg",
               "must be in [0, 90) degrees (0: off)")
        _check(self.z_sign in (1, -1), "z_sign", "must be 1 or -1")
        _check(0.0 <= self.density_quantile < 1.0, "density_quantile", "must be in [0, 1)")
        _one_of(self.outlier_method, "outlier_method", self.OUTLIER_METHODS)
        _check(self.outlier_neighbors >= 2, "outlier_neighbors", "must be >= 2")
        for key in ("outlier_threshold", "outlier_std_ratio", "outlier_radius"):
            _check(getattr(self, key) > 0, key, "must be > 0")
        _check(self.preview_width >= 16 and self.preview_height >= 16, "preview_width",
               "a preview needs at least 16 × 16 pixels")
        _check(self.z_exaggeration == "auto" or (not isinstance(self.z_exaggeration, str)
                                                 and self.z_exaggeration > 0),
               "z_exaggeration", "must be 'auto' or a positive number")


@dataclass(frozen=True)
class RegisterConfig:
    """``[register]``: ``dfd register`` (:mod:`kernels.registration`)."""

    model: str = RegistrationParams.model
    reference: int | None = None
    separations: tuple[int, ...] = (1, 2, 4)
    points: int = RegistrationParams.points
    band_low: float = RegistrationParams.band_low
    band_high: float = RegistrationParams.band_high
    max_side: int = RegistrationParams.max_side
    min_level_side: int = RegistrationParams.min_level_side
    iterations: int = RegistrationParams.iterations
    tolerance: float = RegistrationParams.tolerance

    def __post_init__(self) -> None:
        self.params()
        _check(bool(self.separations) and min(self.separations) >= 1 and 1 in self.separations,
               "separations", "must include 1 and only positive steps")
        _check(self.reference is None or self.reference >= 0, "reference",
               "must be a frame index >= 0")

    def params(self) -> RegistrationParams:
        return _build(RegistrationParams, self)


@dataclass(frozen=True)
class DffConfig:
    """``[dff]``: depth from focus (:mod:`kernels.focus`)."""

    measure: str = FocusParams.measure
    window_sigma: float = FocusParams.window_sigma
    fit: str = FocusParams.fit
    fit_points: int = FocusParams.fit_points
    median_passes: int = FocusParams.median_passes
    noise_weight: float = FocusParams.noise_weight
    peak_separation: int = FocusParams.peak_separation
    max_spread: float = FocusParams.max_spread
    scales: int = FocusParams.scales
    min_confidence: float = FocusParams.min_confidence

    def __post_init__(self) -> None:
        self.params()

    def params(self) -> FocusParams:
        return _build(FocusParams, self)


@dataclass(frozen=True)
class AifConfig:
    """``[aif]``: ``dfd aif`` (:mod:`kernels.aif`, seed 004)."""

    input: str | None = None  # frames | registered | auto; default: as [depth] input
    wavelet: str = AifParams.wavelet
    levels: int = AifParams.levels
    patch: int = AifParams.patch
    stride: int = AifParams.stride
    atoms: int = AifParams.atoms
    sparsity: int = AifParams.sparsity
    train_patches: int = AifParams.train_patches
    train_iterations: int = AifParams.train_iterations
    candidates: int = AifParams.candidates
    low_block: int = AifParams.low_block
    context: int = AifParams.context
    detail_context: int = AifParams.detail_context
    seed: int = AifParams.seed
    blend_sigma: float = 1.5

    def __post_init__(self) -> None:
        self.params()
        if self.input is not None:
            _one_of(self.input, "input", DepthConfig.INPUTS)
        _check(self.blend_sigma >= 0, "blend_sigma", "must be >= 0")

    def params(self) -> AifParams:
        return _build(AifParams, self)


@dataclass(frozen=True)
class PipelineConfig:
    """Every section of the pipeline configuration (``configs/pipeline/default.toml``)."""

    depth: DepthConfig = field(default_factory=DepthConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    geometric: GeometricConfig = field(default_factory=GeometricConfig)
    mrf: MRFConfig = field(default_factory=MRFConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    mesh: MeshOptions = field(default_factory=MeshOptions)
    register: RegisterConfig = field(default_factory=RegisterConfig)
    dff: DffConfig = field(default_factory=DffConfig)
    aif: AifConfig = field(default_factory=AifConfig)
