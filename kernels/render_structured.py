"""Forward model for structured-light acquisitions (seed 002): stripes cast by a defocused
projector onto a textured scene, seen by a sharp or slightly defocused camera.

The camera looks along the projector's axis (seed 002 §3.2: a beam splitter), so a stripe keeps
its image position at every depth and only its blur changes. A pixel at depth ``D`` sees the
stripe pattern blurred by the projector's PSF of spread ``σ_p(D)``
(:class:`kernels.optics.ProjectorDefocus`), then

    radiance = albedo · (ambient + level · pattern),

then the camera's own defocus (the gather model of :func:`kernels.render.defocus`), then shot and
read noise (:func:`kernels.render.sensor_noise`). The flat frame is the same with the pattern at
1, the dark frame with the projector off.

The blurred, pixel-averaged pattern is summed as a Fourier series of the box pattern (each
harmonic scaled by the PSF's transfer function, Eq. 17-18, and by the pixel's sinc), per pixel
with that pixel's ``σ_p``: exact for a Gaussian or a pillbox PSF at one depth, and computed
nothing like the estimator's spatial erf model with its fitted unknowns, so a test cannot pass
by sharing the estimator's arithmetic. Across a depth edge it is a gather model (each pixel
blurred with its own spread): a real projector's light near an edge is partly hidden by the
nearer surface.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.special import j1

from kernels.optics import ProjectorDefocus, ThinLens
from kernels.render import defocus, sensor_noise

PSFS = ("gaussian", "pillbox")
SCENES = ("staircase", "plane", "tilted", "dome", "waves")


@dataclass(frozen=True)
class Projector:
    """A stripe projector: the pattern as the camera sees it (period, duty, orientation), its
    focus distance and aperture radius (mm), its PSF shape and its light level (full scale on
    a white surface). A pillbox of radius ``r`` has the spread ``σ = r/2`` of the Gaussian."""

    period_px: float = 16.0
    duty: float = 0.5
    orientation: str = "vertical"
    focus_distance_mm: float = 380.0
    aperture_radius_mm: float = 4.4
    psf: str = "gaussian"
    level: float = 0.7

    def __post_init__(self) -> None:
        if self.psf not in PSFS:
            raise ValueError(f"psf must be one of {PSFS}, got {self.psf!r}")
        if self.orientation not in ("vertical", "horizontal"):
            raise ValueError(f"orientation must be vertical or horizontal, "
                             f"got {self.orientation!r}")

    def defocus(self, focal_length_px: float) -> ProjectorDefocus:
        return ProjectorDefocus.from_aperture(self.focus_distance_mm, self.aperture_radius_mm,
                                              focal_length_px)


@dataclass(frozen=True)
class Camera:
    """The camera on the projector's axis. ``focus_distance_mm = None`` keeps every depth
    sharp (the seed's set-up, §4.1); a distance defocuses the rest through a thin lens of
    ``lens_radius_mm``. ``ambient`` is the ambient light on a white surface (full scale);
    ``full_well`` electrons at full scale and ``read_noise`` (full scale) make the noise."""

    focal_length_mm: float = 16.0
    pixel_size_mm: float = 0.005
    focus_distance_mm: float | None = None
    lens_radius_mm: float = 1.0
    ambient: float = 0.08
    full_well: float = 20000.0
    read_noise: float = 0.002

    @property
    def focal_length_px(self) -> float:
        return self.focal_length_mm / self.pixel_size_mm

    def mm_per_px(self, depth_mm: float) -> float:
        """Lateral size of a pixel on an object at ``depth_mm`` (pinhole)."""
        return self.pixel_size_mm * depth_mm / self.focal_length_mm

    def blur(self, depth_mm: NDArray) -> NDArray[np.float64]:
        """The camera's own PSF spread (px) at each depth; zero for a sharp camera."""
        if self.focus_distance_mm is None:
            return np.zeros(np.shape(depth_mm))
        lens = ThinLens(self.focal_length_mm, self.lens_radius_mm, 1.0 / self.pixel_size_mm)
        v = float(lens.in_focus_image_distance(self.focus_distance_mm))
        return np.abs(lens.sigma(depth_mm, v))


def _transfer(psf: str, sigma: NDArray, frequency: NDArray) -> NDArray:
    """The PSF's transfer function along one axis at ``frequency`` (cycles/px)."""
    if psf == "gaussian":
        return np.exp(-2.0 * (np.pi * sigma * frequency) ** 2)
    x = 2.0 * np.pi * frequency * (2.0 * sigma)  # the disc's radius is 2σ
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(x > 1e-8, 2.0 * j1(x) / np.where(x > 1e-8, x, 1.0), 1.0)


def stripe_pattern(sigma_px: NDArray, centre0: float, period_px: float, duty: float,
                   psf: str = "gaussian", x0: int = 0, rows_per_chunk: int = 32
                   ) -> NDArray[np.float32]:
    """The blurred box pattern (0 dark, 1 lit) averaged over each pixel, stripes varying along
    axis 1, stripe centres at ``centre0 + kP``, pixel ``x`` covering ``[x − ½, x + ½]``.

    ``p(x) = δ + Σ_{n≥1} 2δ·sinc(nδ)·sinc(n/P)·T(n/P; σ)·cos(2πn(x − c)/P)``, harmonics up to
    where the smallest spread leaves them below 1e-7 (at most 2048).
    """
    sigma = np.abs(np.asarray(sigma_px, np.float64))
    rows, width = sigma.shape
    s_min = max(float(sigma.min()) if sigma.size else 1.0, 0.05)
    n_max = int(min(2048, math.ceil(period_px * 4.0 / s_min) + 8))
    n = np.arange(1, n_max + 1, dtype=np.float64)
    amplitude = 2.0 * duty * np.sinc(n * duty) * np.sinc(n / period_px)
    x = x0 + np.arange(width, dtype=np.float64)
    waves = np.cos(2.0 * np.pi * np.outer(x - centre0, n) / period_px) * amplitude  # (W, N)
    out = np.empty((rows, width), np.float32)
    for r in range(0, rows, rows_per_chunk):
        t = _transfer(psf, sigma[r : r + rows_per_chunk, :, None], n / period_px)
        out[r : r + rows_per_chunk] = duty + np.einsum("rwn,wn->rw", t, waves)
    return out


# ---------------------------------------------------------------------------------------------
# Scenes


def scene_depth(scene: str, shape: tuple[int, int], working_range: tuple[float, float],
                mm_per_px: float, plane_mm: float | None = None) -> NDArray[np.float64]:
    """Depth (mm) of a scene inside ``working_range``; ``mm_per_px`` is the lateral size of a
    pixel on the object (:meth:`Camera.mm_per_px`), so that shapes keep their proportions.

    ``staircase``: the seed's 4 cm stair (§4.6), four 10 mm steps (five treads across x, the
    top one nearest), centred in the range; ``plane``: fronto-parallel at ``plane_mm`` (default
    mid-range); ``tilted``: a plane sloping in x and y over 80 % of the range; ``dome``: a
    spherical cap on the far end of the range, its base radius 48 % of the shorter image side
    and its height half that (at most 80 % of the range); ``waves``: an egg-box surface.
    """
    h, w = shape
    lo, hi = sorted(working_range)
    mid, span = 0.5 * (lo + hi), hi - lo
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    if scene == "staircase":
        if span < 40.0:
            raise ValueError(f"the 4 cm staircase needs a working range of 40 mm, got {span:g}")
        return mid - 20.0 + 10.0 * np.floor(5 * x / w)
    if scene == "plane":
        depth = mid if plane_mm is None else float(plane_mm)
        return np.full(shape, depth)
    if scene == "tilted":
        u = x / max(w - 1, 1) - 0.5
        v = y / max(h - 1, 1) - 0.5
        return mid + 0.8 * span * (0.7 * u + 0.3 * v)
    if scene == "dome":
        base = 0.48 * min(h, w) * mm_per_px
        height = min(0.5 * base, 0.8 * span)
        radius = (base**2 + height**2) / (2 * height)
        r2 = ((y - (h - 1) / 2) ** 2 + (x - (w - 1) / 2) ** 2) * mm_per_px**2
        cap = np.sqrt(np.clip(radius**2 - r2, 0.0, None)) - (radius - height)
        return mid + 0.4 * span - np.clip(cap, 0.0, None)
    if scene == "waves":
        period = min(h, w) / 2
        return mid + 0.4 * span * np.sin(2 * np.pi * x / period) * np.cos(2 * np.pi * y / period)
    raise ValueError(f"unknown scene {scene!r} (known: {', '.join(SCENES)})")


# ---------------------------------------------------------------------------------------------
# Acquisitions


@dataclass(frozen=True)
class StructuredRender:
    """A rendered acquisition: scene frames with their phases and orientations, flat and dark
    frames, calibration frames of a flat target with their depths and phases, and the truth:
    depth (mm) and the projector's blur (px). Frames are float32 in full-scale units."""

    frames: NDArray[np.float32]
    phases_px: tuple[float, ...]
    orientations: tuple[str, ...]
    flat: NDArray[np.float32]
    dark: NDArray[np.float32]
    calibration: NDArray[np.float32]
    calibration_depth_mm: tuple[float, ...]
    calibration_phases_px: tuple[float, ...]
    depth_mm: NDArray[np.float64]
    blur_px: NDArray[np.float64]
    working_range: tuple[float, float]
    description: dict = field(default_factory=dict)


def _image(depth: NDArray, albedo: NDArray, projector: Projector, camera: Camera,
           rng: np.random.Generator, pattern: NDArray | float) -> NDArray[np.float32]:
    radiance = albedo * (camera.ambient + projector.level * pattern)
    sigma_c = camera.blur(depth)
    if np.any(sigma_c > 0):
        radiance = defocus(radiance.astype(np.float32), sigma_c)
    noisy = sensor_noise(np.asarray(radiance, np.float32), rng, camera.full_well,
                         camera.read_noise)
    return np.clip(noisy, 0.0, 1.0).astype(np.float32)


def _pattern(sigma: NDArray, phase: float, orientation: str, projector: Projector) -> NDArray:
    centre0 = phase + 0.5 * projector.duty * projector.period_px
    oriented = sigma if orientation == "vertical" else sigma.T
    p = stripe_pattern(oriented, centre0, projector.period_px, projector.duty, projector.psf)
    return p if orientation == "vertical" else p.T


def render_structured_light(
    depth_mm: NDArray, albedo: NDArray, projector: Projector, camera: Camera,
    phases_px: Sequence[float], working_range: tuple[float, float],
    calibration_depth_mm: Sequence[float], rng: np.random.Generator,
    orientations: Sequence[str] | None = None, calibration_phases_px: Sequence[float] = (0.0,),
    calibration_albedo: float = 0.8,
) -> StructuredRender:
    """Scene frames at each phase (and orientation), flat, dark, and calibration frames of a
    uniform flat target (albedo ``calibration_albedo``) at each of ``calibration_depth_mm`` and
    each of ``calibration_phases_px``, all with the same projector, camera and noise."""
    depth = np.asarray(depth_mm, np.float64)
    albedo = np.asarray(albedo, np.float64)
    if depth.shape != albedo.shape:
        raise ValueError(f"depth {depth.shape} and albedo {albedo.shape} differ in shape")
    orientations = tuple(orientations or [projector.orientation] * len(phases_px))
    blur = projector.defocus(camera.focal_length_px).sigma(depth)
    frames = np.stack([_image(depth, albedo, projector, camera, rng,
                              _pattern(blur, p, o, projector))
                       for p, o in zip(phases_px, orientations, strict=True)])
    flat = _image(depth, albedo, projector, camera, rng, 1.0)
    dark = _image(depth, albedo, projector, camera, rng, 0.0)
    cal, cal_depths, cal_phases = [], [], []
    target = np.full(depth.shape, float(calibration_albedo))
    for d in calibration_depth_mm:
        plane = np.full(depth.shape, float(d))
        sigma = projector.defocus(camera.focal_length_px).sigma(plane)
        for p in calibration_phases_px:
            cal.append(_image(plane, target, projector, camera, rng,
                              _pattern(sigma, p, projector.orientation, projector)))
            cal_depths.append(float(d))
            cal_phases.append(float(p))
    return StructuredRender(
        frames=frames, phases_px=tuple(float(p) for p in phases_px), orientations=orientations,
        flat=flat, dark=dark, calibration=np.stack(cal), calibration_depth_mm=tuple(cal_depths),
        calibration_phases_px=tuple(cal_phases), depth_mm=depth, blur_px=blur,
        working_range=(float(min(working_range)), float(max(working_range))),
        description={"projector": projector.__dict__, "camera": camera.__dict__})
