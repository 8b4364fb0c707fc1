"""Thin-lens defocus optics: the one place where blur, depth and units meet.

Notation follows Ban et al. 2022 (seed 000, §2.2) and ``shared/spec/OPTICS.md``:
``F`` focal length, ``r0`` lens radius, ``v`` image distance, ``D`` object distance (all mm),
``rho`` converts a blur-circle radius on the sensor (mm) into a Gaussian PSF spread in pixels.

Two sweep geometries share one interface (``sigma``, ``search_interval``,
``depth_from_delta_sigma``), so the depth kernels never need to know which one they serve:

- :class:`ImageDistanceSweep`: the sensor or lens moves; frame ``k`` has image distance ``v_k``.
  Depth is the object distance ``D`` in mm.
- :class:`StageSweep`: the object moves; frame ``k`` has stage position ``z_k``. Depth is the
  in-focus stage position ``z*`` in the stack's own unit.

The signed relative blur of a pair ``(i, j)`` is ``Δσ`` with ``Δσ·|Δσ| = σ_i² − σ_j²``
(Eq. 22-23): positive where frame ``i`` is the blurrier one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


class OpticsError(ValueError):
    """An optical parameter or range that no depth can be computed from.

    ``field`` names the parameter, so the command line can report it in one line.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


def _positive(field: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise OpticsError(field, f"must be a positive finite number, got {value!r}")
    return value


def signed_sqrt(x: ArrayLike) -> NDArray[np.float64]:
    """Inverse of ``Δσ ↦ Δσ·|Δσ|``."""
    x = np.asarray(x, dtype=np.float64)
    return np.sign(x) * np.sqrt(np.abs(x))


@dataclass(frozen=True)
class ThinLens:
    """A thin lens and sensor: Eq. 14-15."""

    focal_length_mm: float
    lens_radius_mm: float
    rho_px_per_mm: float

    def __post_init__(self) -> None:
        _positive("optics.focal_length_mm", self.focal_length_mm)
        _positive("optics.lens_radius_mm", self.lens_radius_mm)
        _positive("optics.rho_px_per_mm", self.rho_px_per_mm)

    @property
    def blur_scale(self) -> float:
        """``ρ·r0``: pixels of Gaussian spread per unit of relative defocus ``v·s − 1``."""
        return self.rho_px_per_mm * self.lens_radius_mm

    def vergence(self, depth_mm: ArrayLike) -> NDArray[np.float64]:
        """``s = 1/F − 1/D``, the image-side vergence; a point is in focus where ``v·s = 1``."""
        return 1.0 / self.focal_length_mm - 1.0 / np.asarray(depth_mm, dtype=np.float64)

    def sigma(self, depth_mm: ArrayLike, v_mm: ArrayLike) -> NDArray[np.float64]:
        """Signed PSF spread ``σ = ρ r0 (v s − 1)`` in pixels (Eq. 15 without the modulus).

        The sign says on which side of the sensor the point focuses; blur is ``|σ|``.
        """
        v = np.asarray(v_mm, dtype=np.float64)
        return self.blur_scale * (v * self.vergence(depth_mm) - 1.0)

    def in_focus_image_distance(self, depth_mm: ArrayLike) -> NDArray[np.float64]:
        """``v`` with ``1/D + 1/v = 1/F``."""
        return 1.0 / self.vergence(depth_mm)

    def in_focus_depth(self, v_mm: ArrayLike) -> NDArray[np.float64]:
        """``D`` with ``1/D + 1/v = 1/F``."""
        return 1.0 / (1.0 / self.focal_length_mm - 1.0 / np.asarray(v_mm, dtype=np.float64))

    def blur_difference(self, v1: float, v2: float, s: ArrayLike) -> NDArray[np.float64]:
        """``g(s) = σ1² − σ2² = ρ²r0²(v1 − v2)[(v1 + v2)s² − 2s]`` (Eq. 26-27)."""
        s = np.asarray(s, dtype=np.float64)
        return self.blur_scale**2 * (v1 - v2) * ((v1 + v2) * s * s - 2.0 * s)

    def depth_from_delta_sigma(
        self, delta_sigma: ArrayLike, v1: float, v2: float
    ) -> NDArray[np.float64]:
        """Object distance from the signed relative blur of frames at ``v1``, ``v2`` (Eq. 28-29).

        Takes the ``+`` root of Eq. 28: at ``Δσ = 0`` it puts the point in focus halfway between
        the two settings, ``s = 2/(v1 + v2)``. The ``−`` root would put it near the focal point
        (see OPTICS.md). Where ``1 + (v1 + v2) q < 0`` or the result is not a positive finite
        distance, the depth is NaN: no depth is consistent with that ``Δσ``.
        """
        ds = np.asarray(delta_sigma, dtype=np.float64)
        if v1 == v2:
            raise OpticsError("frames.image_distance_mm", "a pair needs two different settings")
        q = ds * np.abs(ds) / (self.blur_scale**2 * (v1 - v2))
        disc = 1.0 + (v1 + v2) * q
        with np.errstate(invalid="ignore", divide="ignore"):
            s = (1.0 + np.sqrt(disc)) / (v1 + v2)
            depth = 1.0 / (1.0 / self.focal_length_mm - s)
        bad = ~(disc >= 0) | ~np.isfinite(depth) | (depth <= 0)
        return np.where(bad, np.nan, depth)


def _interval_from_blur_difference(lo: float, hi: float) -> tuple[float, float]:
    a, b = sorted((lo, hi))
    return float(signed_sqrt(a)), float(signed_sqrt(b))


@dataclass(frozen=True)
class ImageDistanceSweep:
    """Frames taken at image distances ``v_k`` through one thin lens."""

    lens: ThinLens
    image_distance_mm: tuple[float, ...]

    def __post_init__(self) -> None:
        v = np.asarray(self.image_distance_mm, dtype=np.float64)
        for k, vk in enumerate(v):
            _positive(f"frames[{k}].image_distance_mm", vk)
            if vk <= self.lens.focal_length_mm:
                raise OpticsError(
                    f"frames[{k}].image_distance_mm",
                    f"{vk} mm is not beyond the focal length {self.lens.focal_length_mm} mm; "
                    "no real object focuses there",
                )

    depth_unit = "mm"

    @property
    def n_frames(self) -> int:
        return len(self.image_distance_mm)

    def sigma(self, depth: ArrayLike, k: int) -> NDArray[np.float64]:
        """Signed spread of frame ``k`` for objects at ``depth`` (Eq. 15)."""
        return self.lens.sigma(depth, self.image_distance_mm[k])

    def search_interval(
        self, i: int, j: int, depth_range: tuple[float, float]
    ) -> tuple[float, float]:
        """Bounds ``[α, β]`` of ``Δσ`` for pair ``(i, j)`` over a working depth range (Eq. 30-37).

        ``g(s) = σ_i² − σ_j²`` is a parabola in ``s`` with vertex at ``s = 1/(v_i + v_j)``. Over a
        working range it is monotonic, so its range is spanned by the two ends; the paper's
        cases (Eq. 32-36) are this interval for particular ends (``s = 1/F``, ``1/v_1``,
        ``1/v_2``, ``1/(2F)``). A range that reaches the vertex would make Eq. 28 ambiguous.
        """
        v1, v2 = self.image_distance_mm[i], self.image_distance_mm[j]
        d_min, d_max = depth_range
        s_lo, s_hi = sorted(float(x) for x in self.lens.vergence([d_min, d_max]))
        vertex = 1.0 / (v1 + v2)
        if s_lo <= vertex:
            raise OpticsError(
                "depth_range_mm",
                f"the range reaches objects focused beyond v = {1 / max(s_lo, 1e-300):.4g} mm, "
                "where Eq. 28 has two admissible roots; narrow the working range",
            )
        g = self.lens.blur_difference(v1, v2, [s_lo, s_hi])
        return _interval_from_blur_difference(g[0], g[1])

    def depth_from_delta_sigma(self, delta_sigma: ArrayLike, i: int, j: int) -> NDArray:
        """Eq. 29 for pair ``(i, j)``; NaN where no depth is possible."""
        return self.lens.depth_from_delta_sigma(
            delta_sigma, self.image_distance_mm[i], self.image_distance_mm[j]
        )

    def focus_depths(self) -> NDArray[np.float64]:
        """The object distance in focus in each frame."""
        return self.lens.in_focus_depth(self.image_distance_mm)


@dataclass(frozen=True)
class StageSweep:
    """Frames taken at stage positions ``z_k`` with fixed optics (OPTICS.md, "Stage sweeps").

    ``σ_k² = c²(z_k − z*)² + σ0²``; ``c`` in px per z-unit, ``σ0`` the blur floor in px.
    """

    stage_z: tuple[float, ...]
    blur_slope: float
    blur_floor: float = 0.0
    depth_unit: str = "frame"

    def __post_init__(self) -> None:
        _positive("blur_slope", self.blur_slope)
        if not (math.isfinite(self.blur_floor) and self.blur_floor >= 0):
            raise OpticsError("blur_floor", f"must be finite and >= 0, got {self.blur_floor!r}")

    @property
    def n_frames(self) -> int:
        return len(self.stage_z)

    def sigma(self, depth: ArrayLike, k: int) -> NDArray[np.float64]:
        """Spread of frame ``k`` for surfaces in focus at stage position ``depth``.

        Signed like the thin-lens case: negative before focus, positive after it.
        """
        dz = self.stage_z[k] - np.asarray(depth, dtype=np.float64)
        mag = np.sqrt((self.blur_slope * dz) ** 2 + self.blur_floor**2)
        return np.where(dz < 0, -mag, mag)

    def search_interval(
        self, i: int, j: int, depth_range: tuple[float, float]
    ) -> tuple[float, float]:
        """``σ_i² − σ_j² = c²(z_i − z_j)(z_i + z_j − 2z*)`` is linear in ``z*``: take the ends."""
        zi, zj = self.stage_z[i], self.stage_z[j]
        g = [self.blur_slope**2 * (zi - zj) * (zi + zj - 2.0 * z) for z in depth_range]
        return _interval_from_blur_difference(g[0], g[1])

    def depth_from_delta_sigma(self, delta_sigma: ArrayLike, i: int, j: int) -> NDArray:
        """``z* = (z_i + z_j)/2 − Δσ|Δσ| / (2c²(z_i − z_j))``; the floor ``σ0`` cancels."""
        zi, zj = self.stage_z[i], self.stage_z[j]
        if zi == zj:
            raise OpticsError("frames.stage_z", "a pair needs two different stage positions")
        ds = np.asarray(delta_sigma, dtype=np.float64)
        return 0.5 * (zi + zj) - ds * np.abs(ds) / (2.0 * self.blur_slope**2 * (zi - zj))

    def focus_depths(self) -> NDArray[np.float64]:
        return np.asarray(self.stage_z, dtype=np.float64)

    def with_blur_slope(self, blur_slope: float) -> StageSweep:
        return StageSweep(self.stage_z, blur_slope, self.blur_floor, self.depth_unit)


Sweep = ImageDistanceSweep | StageSweep


def max_abs_delta_sigma(
    sweep: Sweep, pairs: list[tuple[int, int]], depth_range: tuple[float, float]
) -> float:
    """Largest ``|Δσ|`` any pair's search can ask for: how far the blur bank must reach."""
    return max(max(abs(a), abs(b)) for a, b in (sweep.search_interval(i, j, depth_range)
                                                for i, j in pairs))



def object_pixel_size_mm(pixel_size_mm: float, magnification: float = 1.0) -> float:
    """Lateral size of one pixel on the object, ``pixel_size / m`` (mm per pixel).

    ``m`` is the manifest's nominal magnification. Under the thin lens ``m = v/D`` varies
    with depth; across a working range of a few percent of ``D`` the change is below the
    accuracy of the depth itself, so surfaces use one lateral scale (an orthographic view).
    """
    return _positive("optics.pixel_size_mm", pixel_size_mm) / _positive(
        "optics.magnification", magnification)


# σ = k·r (seed 001, Eq. 4). The project's ρ is k / pixel size with k = 1/√2: the CONTRACT §1
# example has ρ = 147.3 px/mm at 0.0048 mm pixels (147.3 · 0.0048 = 0.7070).
GAUSSIAN_SIGMA_PER_RADIUS = 1.0 / math.sqrt(2.0)
FOCUS_SIDES = ("near", "far")


def _agree(a: float, b: float, tolerance: float) -> bool:
    return abs(a - b) <= tolerance * max(abs(a), abs(b))


@dataclass(frozen=True)
class FocusedLens:
    """A thin lens focused at ``focus_distance_mm``: the blur of a single photograph.

    With ``v = 1/(1/F − 1/D_f)`` the sensor distance, a point at ``D`` has blur-circle radius
    ``r = r0·v·|1/D_f − 1/D|`` (OPTICS.md, Eq. 14 with ``v s = 1`` at ``D_f``), whose diameter
    ``2r = F²|D − D_f| / (N·D·(D_f − F))`` is the seed's Eq. 2 (``r0 = F/(2N)``), and Gaussian
    spread ``σ = ρ r = c·|1/D_f − 1/D|`` px with ``c = ρ r0 v`` (Eq. 4). ``σ`` alone cannot say
    on which side of the focal plane a point lies (seed 001 §3.3): ``depth_from_sigma`` needs
    ``focus_side``.
    """

    lens: ThinLens
    focus_distance_mm: float

    def __post_init__(self) -> None:
        d_f = _positive("optics.focus_distance_mm", self.focus_distance_mm)
        if d_f <= self.lens.focal_length_mm:
            raise OpticsError("optics.focus_distance_mm",
                              f"{d_f} mm is not beyond the focal length "
                              f"{self.lens.focal_length_mm} mm; nothing real focuses there")

    @classmethod
    def from_optics(
        cls,
        focal_length_mm: float,
        focus_distance_mm: float,
        *,
        f_number: float | None = None,
        lens_radius_mm: float | None = None,
        pixel_size_mm: float | None = None,
        rho_px_per_mm: float | None = None,
        image_distance_mm: float | None = None,
        magnification: float | None = None,
        tolerance: float = 0.01,
    ) -> FocusedLens:
        """Build from the optics a single-image manifest may hold (CONTRACT §4).

        The aperture comes from ``f_number`` (``r0 = F/(2N)``) or ``lens_radius_mm``; the
        pixel scale from ``pixel_size_mm`` (``ρ = k/p``, ``k = 1/√2``) or ``rho_px_per_mm``.
        Values given twice must agree within ``tolerance`` (relative), and so must
        ``image_distance_mm`` and ``magnification = v/D_f`` with the thin lens; otherwise the
        optics contradict each other and an :class:`OpticsError` names the field.
        """
        focal = _positive("optics.focal_length_mm", focal_length_mm)
        if f_number is None and lens_radius_mm is None:
            raise OpticsError("optics.f_number", "give f_number or lens_radius_mm")
        if pixel_size_mm is None and rho_px_per_mm is None:
            raise OpticsError("optics.pixel_size_mm", "give pixel_size_mm or rho_px_per_mm")
        radius = (focal / (2.0 * _positive("optics.f_number", f_number))
                  if f_number is not None else _positive("optics.lens_radius_mm", lens_radius_mm))
        if f_number is not None and lens_radius_mm is not None:
            given = _positive("optics.lens_radius_mm", lens_radius_mm)
            if not _agree(radius, given, tolerance):
                raise OpticsError("optics.lens_radius_mm",
                                  f"{given} mm contradicts f_number {f_number} "
                                  f"(F/(2N) = {radius:.4g} mm)")
        rho = (GAUSSIAN_SIGMA_PER_RADIUS / _positive("optics.pixel_size_mm", pixel_size_mm)
               if pixel_size_mm is not None else _positive("optics.rho_px_per_mm", rho_px_per_mm))
        if pixel_size_mm is not None and rho_px_per_mm is not None:
            given = _positive("optics.rho_px_per_mm", rho_px_per_mm)
            if not _agree(rho, given, tolerance):
                raise OpticsError("optics.rho_px_per_mm",
                                  f"{given} px/mm contradicts pixel_size_mm {pixel_size_mm} "
                                  f"(1/(√2·p) = {rho:.4g} px/mm)")
        out = cls(ThinLens(focal, radius, rho), focus_distance_mm)
        v = out.image_distance_mm
        if image_distance_mm is not None:
            given = _positive("optics.image_distance_mm", image_distance_mm)
            if not _agree(v, given, tolerance):
                raise OpticsError("optics.image_distance_mm",
                                  f"{given} mm contradicts focus_distance_mm "
                                  f"{focus_distance_mm} (thin lens: v = {v:.4g} mm)")
        if magnification is not None:
            given = _positive("optics.magnification", magnification)
            m = v / out.focus_distance_mm
            if not _agree(m, given, tolerance):
                raise OpticsError("optics.magnification",
                                  f"{given} contradicts focus_distance_mm {focus_distance_mm} "
                                  f"(thin lens: v/D_f = {m:.4g})")
        return out

    @property
    def image_distance_mm(self) -> float:
        """The sensor distance ``v`` that focuses ``D_f``."""
        return float(self.lens.in_focus_image_distance(self.focus_distance_mm))

    @property
    def blur_coefficient(self) -> float:
        """``c = ρ r0 v`` (px·mm): ``σ = c·|1/D_f − 1/D|``."""
        return self.lens.blur_scale * self.image_distance_mm

    @property
    def sigma_at_infinity(self) -> float:
        """The largest blur on the far side, ``c/D_f``: a point at infinity."""
        return self.blur_coefficient / self.focus_distance_mm

    def sigma(self, depth_mm: ArrayLike) -> NDArray[np.float64]:
        """Blur ``σ = c·|1/D_f − 1/D|`` in px of points at ``depth_mm`` (Eq. 2-4)."""
        d = np.asarray(depth_mm, dtype=np.float64)
        return self.blur_coefficient * np.abs(1.0 / self.focus_distance_mm - 1.0 / d)

    def depth_from_sigma(self, sigma_px: ArrayLike, focus_side: str) -> NDArray[np.float64]:
        """Object distance of blur ``σ`` on one side of the focal plane (inverse of ``sigma``).

        ``"far"``: ``D = 1/(1/D_f − σ/c)``, NaN from ``σ ≥ c/D_f`` (beyond infinity);
        ``"near"``: ``D = 1/(1/D_f + σ/c)``, NaN where ``D`` would not exceed ``F``.
        NaN also where ``σ`` is NaN or negative.
        """
        if focus_side not in FOCUS_SIDES:
            raise OpticsError("focus_side", f'must be "near" or "far", got {focus_side!r}')
        s = np.asarray(sigma_px, dtype=np.float64)
        sign = -1.0 if focus_side == "far" else 1.0
        with np.errstate(invalid="ignore", divide="ignore"):
            inv = 1.0 / self.focus_distance_mm + sign * s / self.blur_coefficient
            depth = 1.0 / inv
        bad = ~(s >= 0) | ~(inv > 0) | ~(depth > self.lens.focal_length_mm)
        return np.where(bad, np.nan, depth)
