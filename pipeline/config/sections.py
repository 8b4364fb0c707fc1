"""The pipeline configuration: one frozen dataclass per ``configs/pipeline/*.toml`` section.

These dataclasses are the one place where pipeline defaults live; ``configs/pipeline/
default.toml`` spells them out for users and a test checks that the two agree. Where a kernel
has a parameter object (:class:`~kernels.geometric.reference.GeometricParams`, ...), the section
*is* that object plus the pipeline's own keys (a subclass), and :meth:`params` hands the kernel
its part: a default or a check cannot drift between the kernel and the pipeline.

A section validates its values in ``__post_init__`` (the kernel's own checks first) and raises
``ValueError`` naming the field; :mod:`pipeline.config.loader` turns that into a one-line error
naming where the value came from (a file, ``--set``, or a command-line option).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

from kernels.aif import AifParams
from kernels.backends import BACKENDS, BackendSpec
from kernels.defocus_map.reference import DefocusMapParams
from kernels.focus import FocusParams
from kernels.geometric.reference import GeometricParams
from kernels.mrf.reference import MRFParams
from kernels.optics import BLUR_DEPTH_MODELS
from kernels.propagation import PropagationParams
from kernels.registration import RegistrationParams
from kernels.scale_space import RATIO, SIGMA_MIN, TRUNCATE, BlurBank
from kernels.stereo.reference import StereoParams
from kernels.structured_light.reference import FitParams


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


def kernel_part(kind: type, section: Any) -> Any:
    """The kernel's parameter object inside a section that extends it."""
    return kind(**{f.name: getattr(section, f.name) for f in fields(kind)})


def key_of(section: type, name: str) -> str:
    """The TOML key of a field (``smoothness`` is ``lambda`` in ``[mrf]``)."""
    return getattr(section, "KEYS", {}).get(name, name)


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

    @property
    def kind(self) -> str:
        """The scheduler that runs: a cluster address, scheduler file or local cluster means
        ``distributed``."""
        distributed = self.local_cluster or self.address or self.scheduler_file
        return "distributed" if distributed else self.scheduler

    @property
    def worker_count(self) -> int:
        return self.local_cluster or self.workers


@dataclass(frozen=True)
class GeometricConfig(GeometricParams):
    """``[geometric]``: the Δσ search (§2.2), its blur bank, and what the method keeps."""

    bank_ratio: float = RATIO
    sigma_min: float = SIGMA_MIN
    truncate: float = TRUNCATE
    keep_intermediates: bool = False
    tile: int = 2048
    reference_tile: int = 1024

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in ("tile", "reference_tile"):
            _check(getattr(self, key) >= 0, key, "must be >= 0 (0: the store's chunk)")
        try:
            self.bank(1.0)
        except ValueError as e:
            key = next((k for k in ("bank_ratio", "sigma_min", "truncate") if k in str(e)),
                       "bank_ratio")
            raise ConfigValueError(key, str(e)) from None

    def params(self) -> GeometricParams:
        return kernel_part(GeometricParams, self)

    def tile_for(self, backend: BackendSpec) -> int:
        """Tile side on ``backend`` (0: the store's chunk): ``tile`` on the kernels, whose
        memory is bounded per strip of rows; on the NumPy reference, which holds every bank
        level of a pair's frames at once (about 3 kB per pixel), at most ``reference_tile``."""
        if backend.name != "numpy" or self.tile == 0:
            return self.tile
        return min(self.tile, self.reference_tile) if self.reference_tile else 0

    def bank(self, reach: float) -> BlurBank:
        """The blur bank covering ``|Δσ| ≤ reach``."""
        return BlurBank.covering(reach, ratio=self.bank_ratio, sigma_min=self.sigma_min,
                                 truncate=self.truncate)


@dataclass(frozen=True)
class MRFConfig(MRFParams):
    """``[mrf]``: the MRF method (§2.1) and how it is tiled."""

    whole_image_pixels: int = 1 << 20
    tile_halo: int | str = 96

    KEYS: ClassVar[dict[str, str]] = {"smoothness": "lambda"}

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(self.whole_image_pixels >= 0, "whole_image_pixels", "must be >= 0 (0: always tile)")
        _check(self.tile_halo == "exact" or (isinstance(self.tile_halo, int)
                                              and self.tile_halo >= 0),
               "tile_halo", f'expected "exact" or pixels >= 0, got {self.tile_halo!r}')

    def params(self) -> MRFParams:
        return kernel_part(MRFParams, self)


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
class RegisterConfig(RegistrationParams):
    """``[register]``: ``dfd register`` (:mod:`kernels.registration`)."""

    reference: int | None = None
    separations: tuple[int, ...] = (1, 2, 4)

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(bool(self.separations) and min(self.separations) >= 1 and 1 in self.separations,
               "separations", "must include 1 and only positive steps")
        _check(self.reference is None or self.reference >= 0, "reference",
               "must be a frame index >= 0")

    def params(self) -> RegistrationParams:
        return kernel_part(RegistrationParams, self)


@dataclass(frozen=True)
class DffConfig(FocusParams):
    """``[dff]``: depth from focus (:mod:`kernels.focus`)."""

    def params(self) -> FocusParams:
        return kernel_part(FocusParams, self)


@dataclass(frozen=True)
class AifConfig(AifParams):
    """``[aif]``: ``dfd aif`` (:mod:`kernels.aif`, seed 004)."""

    method: str = "sr"
    input: str | None = None  # frames | registered | auto; default: as [depth] input
    blend_sigma: float = 1.5

    METHODS: ClassVar[tuple[str, ...]] = ("sr", "pick", "argmax")

    def __post_init__(self) -> None:
        _one_of(self.method, "method", self.METHODS)
        super().__post_init__()
        if self.input is not None:
            _one_of(self.input, "input", DepthConfig.INPUTS)
        _check(self.blend_sigma >= 0, "blend_sigma", "must be >= 0")

    def params(self) -> AifParams:
        return kernel_part(AifParams, self)


@dataclass(frozen=True)
class StereoConfig(StereoParams):
    """``[stereo]``: ``dfd depth --method stereo`` (seed 003) and how its groups are fused."""

    disparity_range: tuple[int, int] | None = None
    fusion: str = "confidence"

    FUSIONS: ClassVar[tuple[str, ...]] = ("confidence", "dfeet")

    def __post_init__(self) -> None:
        super().__post_init__()
        _one_of(self.fusion, "fusion", self.FUSIONS)
        if self.disparity_range is not None:
            lo, hi = self.disparity_range
            _check(lo <= hi, "disparity_range", f"inverted range {list(self.disparity_range)}")

    def params(self) -> StereoParams:
        return kernel_part(StereoParams, self)


@dataclass(frozen=True)
class DefocusMapConfig(DefocusMapParams):
    """``[defocus_map]``: the single-image defocus map (seed 001; :mod:`kernels.defocus_map`).

    ``frame``: which frame of a stack (an index, or ``"all"``); a single-image store needs
    none. ``whole_image_pixels``: up to this size the map is computed on the whole image as
    one tile (segments and propagation are whole-image operations); beyond, on the store's
    tiles with the method's halo (``segment_context`` widens it).
    """

    frame: int | str | None = None
    whole_image_pixels: int = 1 << 22

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(self.frame is None or self.frame == "all"
               or (isinstance(self.frame, int) and self.frame >= 0),
               "frame", f'must be a frame index >= 0 or "all", got {self.frame!r}')
        _check(self.whole_image_pixels >= 0, "whole_image_pixels",
               "must be >= 0 (0: always tile)")

    def params(self) -> DefocusMapParams:
        return kernel_part(DefocusMapParams, self)


@dataclass(frozen=True)
class PropagationConfig(PropagationParams):
    """``[propagation]``: ``dfd propagate``, edge-aware filling of pixels without depth
    (:mod:`kernels.propagation`)."""

    def params(self) -> PropagationParams:
        return kernel_part(PropagationParams, self)


@dataclass(frozen=True)
class StructuredLightConfig(FitParams):
    """``[structured_light]``: projected stripes (seed 002; :mod:`kernels.structured_light`).

    The kernel's profile fit and fusion, plus: ``model``, the calibration curve (``spline``
    or ``thin-lens``, :func:`kernels.optics.calibrate_blur_depth`); ``reach``: a pixel whose
    ``flat − dark`` is below this share of its 99th percentile is not reached by the pattern;
    ``calibration_crop`` and ``plan_crop``: the central crops (px) the calibration blur and the
    frames' stripe positions and levels are measured on.
    """

    model: str = "spline"
    reach: float = 0.05
    calibration_crop: int = 512
    plan_crop: int = 1024

    def __post_init__(self) -> None:
        super().__post_init__()
        _one_of(self.model, "model", BLUR_DEPTH_MODELS)
        _check(0.0 <= self.reach < 1.0, "reach", "must be in [0, 1)")
        for key in ("calibration_crop", "plan_crop"):
            _check(getattr(self, key) >= 32, key, "must be >= 32 px")

    def params(self) -> FitParams:
        return kernel_part(FitParams, self)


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
    defocus_map: DefocusMapConfig = field(default_factory=DefocusMapConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)
    structured_light: StructuredLightConfig = field(default_factory=StructuredLightConfig)
    propagation: PropagationConfig = field(default_factory=PropagationConfig)

    def source_of(self, section: str, key: str) -> str:
        """Where the value of ``section.key`` came from, as the user typed it: ``--device
        (depth.device)``, ``DFD_BACKEND (depth.backend)``, ``my.toml: depth.backend``; the
        key itself for a default. The loader records it (:func:`pipeline.config.build_config`).
        """
        return self.__dict__.get("_sources", {}).get((section, key), f"{section}.{key}")
