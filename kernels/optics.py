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

from kernels.geometric.reference import default_k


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


# --- depth of field: planning focus settings (thesis 003, §2.2.1 Eq. 22-25, §3.1 Eq. 33) ----


def circle_of_confusion_mm(coc_px: float | None, coc_um: float | None,
                           pixel_size_mm: float | None) -> float:
    """The acceptable blur-circle *diameter* on the sensor, in mm, from pixels or µm.

    Exactly one of ``coc_px`` (needs ``pixel_size_mm``) and ``coc_um`` must be given.
    """
    if (coc_px is None) == (coc_um is None):
        raise OpticsError("coc", "give the circle of confusion in pixels or in µm, not both")
    if coc_um is not None:
        return _positive("coc_um", coc_um) * 1e-3
    if pixel_size_mm is None:
        raise OpticsError("optics.pixel_size_mm", "needed to turn a CoC in pixels into mm")
    return _positive("coc_px", coc_px) * _positive("optics.pixel_size_mm", pixel_size_mm)


def lens_with_f_number(lens: ThinLens, f_number: float) -> ThinLens:
    """The same lens stopped to ``F/N``: aperture diameter ``A = F/N`` (Eq. 18), ``r0 = A/2``."""
    n = _positive("optics.f_number", f_number)
    return ThinLens(lens.focal_length_mm, lens.focal_length_mm / (2.0 * n), lens.rho_px_per_mm)


@dataclass(frozen=True)
class DepthOfField:
    """One focus setting and the depths it images with a blur circle no wider than the CoC."""

    focus_distance_mm: float
    image_distance_mm: float
    near_mm: float
    far_mm: float  # math.inf when focused at or beyond the hyperfocal distance
    # ``focus_distance_mm`` is math.inf for a lens focused at infinity (``v = F``)

    def as_dict(self) -> dict[str, float | list[float | None]]:
        """CONTRACT §6 form; an infinite far limit is written as ``null``."""
        far = None if math.isinf(self.far_mm) else self.far_mm
        focus = None if math.isinf(self.focus_distance_mm) else self.focus_distance_mm
        return {"focus_distance_mm": focus,
                "image_distance_mm": self.image_distance_mm, "dof_mm": [self.near_mm, far]}


def _coc_ratio(lens: ThinLens, coc_mm: float) -> float:
    """``k = c/A``: the CoC as a fraction of the aperture diameter; DOF needs ``k < 1``."""
    k = _positive("coc", coc_mm) / (2.0 * lens.lens_radius_mm)
    if k >= 1.0:
        raise OpticsError("coc", f"{coc_mm} mm is not smaller than the aperture "
                                 f"{2 * lens.lens_radius_mm} mm: every depth would be in focus")
    return k


def _depth_of_image_vergence(lens: ThinLens, y: float) -> float:
    """Object distance with ``1/u = y`` (``math.inf`` for ``y <= 0``: beyond infinity)."""
    return math.inf if y <= 0 else 1.0 / y


def depth_of_field_at_image_distance(lens: ThinLens, v_mm: float, coc_mm: float) -> DepthOfField:
    """The DOF of the sensor at image distance ``v``, exact for the thin lens of Eq. 14-15.

    The blur-circle diameter of an object at ``u`` is ``b = A·|v·s − 1|`` with ``s = 1/F − 1/u``
    and ``A = 2 r0`` (OPTICS.md, twice the radius ``r``). ``b ≤ c`` holds for
    ``1/u ∈ [1/F − (1 + k)/v, 1/F − (1 − k)/v]`` with ``k = c/A``; with the focus distance
    ``S`` (``1/S = 1/F − 1/v``) the limits are

        u_near = F·S·A / (F·A + c·(S − F)),     u_far = F·S·A / (F·A − c·(S − F)),

    and ``u_far`` is infinite from the hyperfocal distance ``S_hyp = F·(1 + A/c)`` on. The
    thesis's Eq. 23-25 (in its sign convention ``s < 0``) are these with ``c`` replaced by
    ``c·A/(A + c)``, i.e. with the blur measured against the sensor distance instead of the
    image's: they agree to first order in ``c/A`` (``tests/test_depth_of_field.py``).
    """
    k = _coc_ratio(lens, coc_mm)
    v = _positive("image_distance_mm", v_mm)
    f = lens.focal_length_mm
    if v < f:
        raise OpticsError("image_distance_mm", f"{v} mm is short of the focal length {f} mm")
    return DepthOfField(
        focus_distance_mm=math.inf if v == f else float(lens.in_focus_depth(v)),
        image_distance_mm=v,
        near_mm=_depth_of_image_vergence(lens, 1.0 / f - (1.0 - k) / v),
        far_mm=_depth_of_image_vergence(lens, 1.0 / f - (1.0 + k) / v))


def depth_of_field(lens: ThinLens, focus_distance_mm: float, coc_mm: float) -> DepthOfField:
    """The DOF when focused at ``focus_distance_mm``
    (see :func:`depth_of_field_at_image_distance`)."""
    s = _positive("focus_distance_mm", focus_distance_mm)
    if s <= lens.focal_length_mm:
        raise OpticsError("focus_distance_mm",
                          f"{s} mm is not beyond the focal length {lens.focal_length_mm} mm")
    return depth_of_field_at_image_distance(lens, float(lens.in_focus_image_distance(s)), coc_mm)


def hyperfocal_distance(lens: ThinLens, coc_mm: float) -> float:
    """``S_hyp = F·(1 + A/c)``: focused there, the DOF reaches infinity (thesis Eq. 25: ``F·A/c``
    in its approximation)."""
    return lens.focal_length_mm * (1.0 + 1.0 / _coc_ratio(lens, coc_mm))


@dataclass(frozen=True)
class FocusPlan:
    """Focus settings ordered near to far whose DOFs cover a depth range (thesis Eq. 33)."""

    settings: tuple[DepthOfField, ...]
    coc_mm: float
    overlap: float

    @property
    def covers_mm(self) -> tuple[float, float]:
        return self.settings[0].near_mm, self.settings[-1].far_mm

    def as_dict(self) -> dict[str, object]:
        """CONTRACT §6: ``{"settings": [...], "covers_mm": [near, far]}`` (far ``null`` = ∞)."""
        near, far = self.covers_mm
        return {"settings": [s.as_dict() for s in self.settings],
                "covers_mm": [near, None if math.isinf(far) else far],
                "coc_mm": self.coc_mm, "overlap": self.overlap}


MAX_FOCUS_SETTINGS = 10_000


def plan_focus_settings(lens: ThinLens, near_mm: float, far_mm: float, coc_mm: float,
                        overlap: float = 0.0) -> FocusPlan:
    """The fewest focus settings whose DOFs cover ``[near, far]`` (``far`` may be ``inf``).

    The thesis's rule (§3.1, Fig. 3-1): the first DOF starts at ``near``, and each next DOF's near
    limit meets the previous one's far limit; with ``overlap = f`` it starts a fraction ``f`` of
    the previous DOF's depth before that far limit. A setting whose near limit is ``u_n`` has
    ``v = (1 − k)/(1/F − 1/u_n)``. Starting each DOF as far as the previous one allows is
    optimal: the DOF's ends both grow with ``v``, so no other chain reaches further with as many
    settings. Without overlap, ``1/F − 1/u`` is ``(1 ± k)/v`` at the limits, so every DOF spans
    the same ``log((1 + k)/(1 − k))`` in ``log(1/F − 1/u)`` and the count has a closed form
    (the tests check against it).
    """
    near = _positive("near_mm", near_mm)
    far = float(far_mm)
    if not far > near:
        raise OpticsError("far_mm", f"must be greater than near ({near} mm), got {far_mm!r}")
    if near <= lens.focal_length_mm:
        raise OpticsError("near_mm", f"{near} mm is not beyond the focal length "
                                     f"{lens.focal_length_mm} mm")
    if not 0.0 <= overlap < 1.0:
        raise OpticsError("overlap", f"must be in [0, 1), got {overlap!r}")
    k = _coc_ratio(lens, coc_mm)
    inv_f = 1.0 / lens.focal_length_mm
    settings: list[DepthOfField] = []
    start = near
    while True:
        if start >= lens.focal_length_mm / k:  # focused at infinity, the DOF starts at F/k
            dof = depth_of_field_at_image_distance(lens, lens.focal_length_mm, coc_mm)
        else:
            v = (1.0 - k) / (inv_f - 1.0 / start)
            dof = depth_of_field_at_image_distance(lens, v, coc_mm)
            # the computed near limit equals ``start`` up to rounding; keep the chain exact
            dof = DepthOfField(dof.focus_distance_mm, dof.image_distance_mm, start, dof.far_mm)
        settings.append(dof)
        if dof.far_mm >= far:
            return FocusPlan(tuple(settings), coc_mm, overlap)
        if len(settings) >= MAX_FOCUS_SETTINGS:
            raise OpticsError("coc", f"more than {MAX_FOCUS_SETTINGS} settings would be needed")
        start = dof.far_mm - overlap * (dof.far_mm - dof.near_mm)


# --- planning a DFD sweep for the geometric method (seed 000, §3-4) -------------------------


@dataclass(frozen=True)
class DfdSweepPlan:
    """One image-distance sweep over a depth range, with the pair offset ``K`` of §3.

    ``neighbour_blur_px``: the largest σ a frame gives a point focused in the next frame.
    ``range_blur_px``: σ of a point at one end of the range in the frame focused at the other
    (the largest blur of the sweep, what the blur bank must reach). ``blur_difference_px``: the
    smallest, over the K-pairs, of the pair's Δσ span ``β − α`` over the range (Eq. 30-37).
    """

    depth_range_mm: tuple[float, float]
    image_distance_mm: tuple[float, ...]
    k: int
    neighbour_blur_px: float
    range_blur_px: float
    blur_difference_px: float
    enough_blur_difference: bool

    @property
    def frames(self) -> int:
        return len(self.image_distance_mm)

    @property
    def step_mm(self) -> float:
        """Mean image-distance step between neighbouring frames (the steps are even in 1/v)."""
        v = self.image_distance_mm
        return abs(v[-1] - v[0]) / max(len(v) - 1, 1)

    def as_dict(self) -> dict[str, object]:
        return {"depth_range_mm": list(self.depth_range_mm), "frames": self.frames, "k": self.k,
                "step_mm": self.step_mm, "image_distance_mm": list(self.image_distance_mm),
                "neighbour_blur_px": self.neighbour_blur_px,
                "range_blur_px": self.range_blur_px,
                "blur_difference_px": self.blur_difference_px,
                "enough_blur_difference": self.enough_blur_difference}


def _sweep_over(lens: ThinLens, lo: float, hi: float, frames: int) -> ImageDistanceSweep:
    """``frames`` settings focused from ``lo`` to ``hi``, evenly in ``1/v`` (as simulated)."""
    s = np.linspace(float(lens.vergence(lo)), float(lens.vergence(hi)), frames)
    return ImageDistanceSweep(lens, tuple(float(x) for x in 1.0 / s))


def plan_dfd_sweeps(lens: ThinLens, depth_range_mm: tuple[float, float],
                    max_range_blur_px: float = 8.0, neighbour_blur_px: float = 0.7,
                    min_blur_difference_px: float = 4.0) -> tuple[DfdSweepPlan, ...]:
    """Sweeps (fewest first) whose frames, step and ``K`` suit the geometric method.

    - **Range.** Blur is linear in the vergence ``s = 1/F − 1/D`` (Eq. 15), so a range whose
      end-to-end blur exceeds ``max_range_blur_px`` is split into sub-ranges of equal vergence
      span, one sweep each; their depth maps are fused afterwards (``kernels.depth_fusion``).
    - **Step and frames.** Frames focus from the near to the far end of the (sub-)range, evenly
      in ``1/v``; the fewest frames whose neighbour blur is at most ``neighbour_blur_px``.
    - **K.** §4: the blur difference of pairs ``(i, i + K)`` grows with ``K`` and a small ``K``
      cannot guarantee accuracy; the paper's advice is ``K`` at 30-40 % of ``N``
      (:func:`kernels.geometric.reference.default_k`). ``K`` starts there and grows until every
      pair's Δσ span over the range, ``β − α``, reaches ``min_blur_difference_px`` (a search
      that resolves Δσ to ``δ`` px tells ``(β − α)/δ`` depths apart). Where even ``K = N − 1``
      falls short, the range is too shallow for this aperture: ``enough_blur_difference`` is
      False.
    """
    lo, hi = (float(x) for x in depth_range_mm)
    if not 0 < lo < hi:
        raise OpticsError("depth_range_mm", f"needs 0 < near < far, got {list(depth_range_mm)}")
    for name, value in (("max_range_blur_px", max_range_blur_px),
                        ("neighbour_blur_px", neighbour_blur_px),
                        ("min_blur_difference_px", min_blur_difference_px)):
        _positive(name, value)
    if lo <= lens.focal_length_mm:
        raise OpticsError("depth_range_mm", f"{lo} mm is not beyond the focal length")
    whole = _sweep_over(lens, lo, hi, 2)
    range_blur = float(abs(whole.sigma(hi, 0)))
    pieces = max(1, math.ceil(range_blur / max_range_blur_px - 1e-9))
    s_edges = np.linspace(float(lens.vergence(lo)), float(lens.vergence(hi)), pieces + 1)
    d_edges = [float(1.0 / (1.0 / lens.focal_length_mm - s)) for s in s_edges]
    d_edges[0], d_edges[-1] = lo, hi
    plans = []
    for a, b in zip(d_edges[:-1], d_edges[1:], strict=True):
        frames = 2
        while True:
            sweep = _sweep_over(lens, a, b, frames)
            focus = sweep.focus_depths()
            blur = max(abs(float(sweep.sigma(focus[i], i + 1))) for i in range(frames - 1))
            if blur <= neighbour_blur_px or frames >= 1000:
                break
            frames += 1
        k, difference = default_k(frames), 0.0
        while True:
            intervals = [sweep.search_interval(i, i + k, (a, b)) for i in range(frames - k)]
            difference = min(beta - alpha for alpha, beta in intervals)
            if difference >= min_blur_difference_px or k == frames - 1:
                break
            k += 1
        plans.append(DfdSweepPlan(
            depth_range_mm=(a, b), image_distance_mm=sweep.image_distance_mm, k=k,
            neighbour_blur_px=blur, range_blur_px=float(abs(sweep.sigma(b, 0))),
            blur_difference_px=float(difference),
            enough_blur_difference=bool(difference >= min_blur_difference_px)))
    return tuple(plans)


# --- three-view stereo: triangulation (thesis 003, Eq. 13-14; CONTRACT §6) ------------------


def depth_from_disparity(disparity_px: ArrayLike, focal_length_px: float,
                         baseline_mm: float) -> NDArray[np.float64]:
    """``Z = f·B/d`` in mm for rectified views ``B`` apart (the thesis's Eq. 14 for parallel
    cameras, whose convergence distance is infinite); NaN where ``d ≤ 0`` or not finite."""
    f = _positive("stereo.focal_length_px", focal_length_px)
    b = _positive("stereo.baseline_mm", baseline_mm)
    d = np.asarray(disparity_px, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d > 0, f * b / d, np.nan)


def disparity_from_depth(depth_mm: ArrayLike, focal_length_px: float,
                         baseline_mm: float) -> NDArray[np.float64]:
    """``d = f·B/Z`` in px between neighbouring views."""
    f = _positive("stereo.focal_length_px", focal_length_px)
    b = _positive("stereo.baseline_mm", baseline_mm)
    return f * b / np.asarray(depth_mm, dtype=np.float64)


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


# ---------------------------------------------------------------------------------------------
# Structured light (seed 002): the projector's defocus as the camera sees it, and the
# calibration curve that turns a fitted stripe blur into depth.

BLUR_DEPTH_MODELS = ("thin-lens", "spline")


@dataclass(frozen=True)
class ProjectorDefocus:
    """Blur of a projected pattern against depth: ``σ² = a²(1/D − 1/D_p)² + σ0²`` (px).

    Seed 002, Eq. 1-4 applied to the projector's lens: a projector focused at ``D_p`` with
    aperture radius ``A`` lights a point at distance ``D`` with a disc of radius
    ``A·|D − D_p|/D_p`` on the object. The camera looks along the projector's axis (the beam
    splitter of §3.2), so with focal length ``f_px`` in pixels it sees that disc as
    ``A·f_px·|1/D_p − 1/D|`` px: the pattern's blur is linear in ``1/D`` on each side of the
    focus, and the camera's own magnification cancels. ``a`` is that product times the
    Gaussian spread per unit disc radius (:meth:`from_aperture`); ``σ0`` is a floor for
    whatever blurs a focused pattern too (the projector's pixels, diffraction).
    """

    focus_distance_mm: float
    blur_coefficient: float
    blur_floor: float = 0.0

    def __post_init__(self) -> None:
        _positive("projector.focus_distance_mm", self.focus_distance_mm)
        _positive("projector.blur_coefficient", self.blur_coefficient)
        if not (math.isfinite(self.blur_floor) and self.blur_floor >= 0):
            raise OpticsError("projector.blur_floor",
                              f"must be finite and >= 0, got {self.blur_floor!r}")

    @classmethod
    def from_aperture(cls, focus_distance_mm: float, aperture_radius_mm: float,
                      focal_length_px: float, spread_per_radius: float = 0.5,
                      blur_floor: float = 0.0) -> ProjectorDefocus:
        """``a = κ·A·f_px``; ``κ = 1/2`` is the per-axis standard deviation of a uniform disc
        of unit radius (the pillbox of §4.4 and its Gaussian of equal variance)."""
        a = (_positive("projector.aperture_radius_mm", aperture_radius_mm)
             * _positive("camera.focal_length_px", focal_length_px)
             * _positive("spread_per_radius", spread_per_radius))
        return cls(focus_distance_mm, a, blur_floor)

    def sigma(self, depth_mm: ArrayLike) -> NDArray[np.float64]:
        """``σ(D)`` in pixels."""
        d = self.blur_coefficient * (1.0 / np.asarray(depth_mm, dtype=np.float64)
                                     - 1.0 / self.focus_distance_mm)
        return np.sqrt(d * d + self.blur_floor**2)

    def side(self, working_range: tuple[float, float]) -> str:
        """Which side of the focus a working range lies on; a range across it is an error.

        ``σ`` is the same at ``1/D_p ± δ``, so a range that holds ``D_p`` gives every blur two
        depths; it must lie on one side (touching the focus is allowed).
        """
        lo, hi = sorted(float(x) for x in working_range)
        if lo >= self.focus_distance_mm:
            return "far"
        if hi <= self.focus_distance_mm:
            return "near"
        raise OpticsError(
            "depth_range_mm",
            f"the working range [{lo:g}, {hi:g}] mm holds the projector's focus at "
            f"{self.focus_distance_mm:.4g} mm, where the blur is the same on both sides; "
            "the range must lie on one side of it")

    def depth_from_sigma(self, sigma_px: ArrayLike, side: str) -> NDArray[np.float64]:
        """``1/D = 1/D_p ∓ √(σ² − σ0²)/a`` (``−`` beyond the focus); NaN for no real depth.

        A blur below the floor is put at the focus.
        """
        if side not in FOCUS_SIDES:
            raise OpticsError("side", f"must be one of {FOCUS_SIDES}, got {side!r}")
        s = np.asarray(sigma_px, dtype=np.float64)
        defocus = np.sqrt(np.clip(s * s - self.blur_floor**2, 0.0, None)) / self.blur_coefficient
        sign = -1.0 if side == "far" else 1.0
        u = 1.0 / self.focus_distance_mm + sign * defocus
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(u > 0, 1.0 / u, np.nan)


def _calibration_samples(depth_mm: ArrayLike, sigma_px: ArrayLike,
                         weights: ArrayLike | None) -> tuple[NDArray, NDArray, NDArray]:
    """Calibration samples merged per distinct depth: depths ascending, weighted mean blur."""
    d = np.asarray(depth_mm, dtype=np.float64).ravel()
    s = np.asarray(sigma_px, dtype=np.float64).ravel()
    w = np.ones_like(d) if weights is None else np.asarray(weights, np.float64).ravel()
    if not (d.shape == s.shape == w.shape):
        raise OpticsError("calibration", "depths, blurs and weights differ in length")
    ok = np.isfinite(d) & np.isfinite(s) & np.isfinite(w) & (w > 0) & (d > 0)
    d, s, w = d[ok], s[ok], w[ok]
    depths, inverse = np.unique(d, return_inverse=True)
    if len(depths) < 3:
        raise OpticsError("calibration", f"needs frames at 3 or more distinct depths with a "
                                         f"measured blur, has {len(depths)}")
    wsum = np.bincount(inverse, w)
    return depths, np.bincount(inverse, w * s) / wsum, wsum


def fit_projector_defocus(depth_mm: ArrayLike, sigma_px: ArrayLike,
                          weights: ArrayLike | None = None) -> ProjectorDefocus:
    """Least-squares fit of :class:`ProjectorDefocus` to calibration blurs of a flat target.

    In ``u = 1/D`` the model is ``σ = √(a²(u − u_p)² + σ0²)``: for each focus ``u_p`` on a grid
    around the samples ``a`` follows by linear least squares (no floor), the best grid point
    starts a bounded nonlinear fit of ``(a, u_p, σ0)``. Samples at one depth are merged first.
    """
    from scipy.optimize import least_squares

    depths, sigmas, w = _calibration_samples(depth_mm, sigma_px, weights)
    u = 1.0 / depths
    span = float(u.max() - u.min())
    best = None
    for up in np.linspace(u.min() - 3 * span, u.max() + 3 * span, 601):
        x = np.abs(u - up)
        den = float(np.sum(w * x * x))
        if den <= 0:
            continue
        a = float(np.sum(w * x * sigmas)) / den
        sse = float(np.sum(w * (a * x - sigmas) ** 2))
        if a > 0 and (best is None or sse < best[0]):
            best = (sse, a, up)
    if best is None:
        raise OpticsError("calibration", "the calibration blurs fit no projector focus")
    scale = math.sqrt(np.mean(w))

    def residual(p: NDArray) -> NDArray:
        a, up, floor = p
        return np.sqrt(w) / scale * (np.sqrt((a * (u - up)) ** 2 + floor**2) - sigmas)

    start = np.array([best[1], best[2], 0.05 * float(sigmas.min())])
    fit = least_squares(residual, start, bounds=([1e-12, -np.inf, 0.0], [np.inf, np.inf, np.inf]),
                        x_scale=np.array([best[1], span, 0.1]), xtol=1e-12, ftol=1e-12)
    a, up, floor = (float(v) for v in fit.x)
    if up <= 0:
        raise OpticsError("calibration", "the fitted projector focus lies beyond infinity; "
                                         "the calibration blurs do not follow the thin lens")
    return ProjectorDefocus(1.0 / up, a, floor)


@dataclass(frozen=True)
class ThinLensBlurCurve:
    """Depth from blur by the thin-lens projector model, on the working range's side of focus."""

    defocus: ProjectorDefocus
    side: str
    model = "thin-lens"

    def sigma(self, depth_mm: ArrayLike) -> NDArray[np.float64]:
        return self.defocus.sigma(depth_mm)

    def depth_from_sigma(self, sigma_px: ArrayLike) -> NDArray[np.float64]:
        return self.defocus.depth_from_sigma(sigma_px, self.side)

    def describe(self) -> dict[str, float | str]:
        return {"model": self.model, "side": self.side,
                "focus_distance_mm": self.defocus.focus_distance_mm,
                "blur_coefficient_px_mm": self.defocus.blur_coefficient,
                "blur_floor_px": self.defocus.blur_floor}


@dataclass(frozen=True)
class SplineBlurCurve:
    """Depth from blur by monotone (PCHIP) interpolation of the calibration samples.

    Interpolates ``1/D`` against ``σ``, where the thin lens makes the curve nearly straight,
    and extends it straight beyond the outermost samples (their end slopes).
    """

    depth_mm: tuple[float, ...]
    sigma_px: tuple[float, ...]
    model = "spline"

    def __post_init__(self) -> None:
        s = np.diff(np.asarray(self.sigma_px))
        if len(self.depth_mm) < 2 or not (np.all(s > 0) or np.all(s < 0)):
            raise OpticsError("calibration", "the spline needs blurs strictly monotone in depth")

    def _curve(self, x: NDArray, y: NDArray, at: ArrayLike) -> NDArray[np.float64]:
        from scipy.interpolate import PchipInterpolator

        order = np.argsort(x)
        x, y = x[order], y[order]
        at = np.asarray(at, dtype=np.float64)
        inside = PchipInterpolator(x, y, extrapolate=True)(np.clip(at, x[0], x[-1]))
        lo = (y[1] - y[0]) / (x[1] - x[0])
        hi = (y[-1] - y[-2]) / (x[-1] - x[-2])
        return inside + np.where(at < x[0], lo * (at - x[0]), 0.0) + np.where(
            at > x[-1], hi * (at - x[-1]), 0.0)

    def sigma(self, depth_mm: ArrayLike) -> NDArray[np.float64]:
        u = 1.0 / np.asarray(self.depth_mm)
        return self._curve(u, np.asarray(self.sigma_px), 1.0 / np.asarray(depth_mm, np.float64))

    def depth_from_sigma(self, sigma_px: ArrayLike) -> NDArray[np.float64]:
        u = self._curve(np.asarray(self.sigma_px), 1.0 / np.asarray(self.depth_mm), sigma_px)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(u > 0, 1.0 / u, np.nan)

    def describe(self) -> dict[str, object]:
        return {"model": self.model, "depth_mm": list(self.depth_mm),
                "sigma_px": list(self.sigma_px)}


BlurDepthCurve = ThinLensBlurCurve | SplineBlurCurve


def calibrate_blur_depth(depth_mm: ArrayLike, sigma_px: ArrayLike,
                         working_range: tuple[float, float], model: str = "spline",
                         weights: ArrayLike | None = None) -> BlurDepthCurve:
    """The blur → depth curve from calibration blurs of a flat target (seed 002 §4.6).

    ``spline`` (the default) interpolates the samples that bracket the working range, which
    must be strictly monotone there. ``thin-lens`` fits :class:`ProjectorDefocus` and inverts
    it on the working range's side of the focus; a range across the focus raises. Either way a
    blur that two depths of the range share is refused: there is no side-of-focus guess.

    The spline is the default because the blur a fit measures is more than the projector's:
    the camera's own defocus (which varies with depth unless the camera is sharp everywhere),
    the PSF's true shape and the fit's own biases are in the calibration frames exactly as in
    the scene, and the spline absorbs them all; the thin lens absorbs only a constant floor.
    On rendered scenes the two agree with a sharp camera, and the spline is better with a
    slightly defocused one (``benchmarks/STRUCTURED_LIGHT.md``). The thin lens remains the
    choice for sparse calibrations that must be extended beyond their depths.
    """
    if model not in BLUR_DEPTH_MODELS:
        raise OpticsError("model", f"must be one of {BLUR_DEPTH_MODELS}, got {model!r}")
    lo, hi = sorted(float(x) for x in working_range)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise OpticsError("depth_range_mm", f"needs 0 < near < far, got {working_range!r}")
    depths, sigmas, w = _calibration_samples(depth_mm, sigma_px, weights)
    if model == "thin-lens":
        defocus = fit_projector_defocus(depths, sigmas, w)
        return ThinLensBlurCurve(defocus, defocus.side((lo, hi)))
    # the samples inside the range and the nearest one beyond each end
    first = max(int(np.searchsorted(depths, lo, side="right")) - 1, 0)
    last = min(int(np.searchsorted(depths, hi, side="left")), len(depths) - 1)
    d, s = depths[first : last + 1], sigmas[first : last + 1]
    step = np.diff(s)
    if len(d) < 2 or not (np.all(step > 0) or np.all(step < 0)):
        pairs = ", ".join(f"{a:g} mm: {b:.3f} px" for a, b in zip(d, s, strict=True))
        raise OpticsError(
            "calibration",
            f"the blur is not monotone in depth over the working range [{lo:g}, {hi:g}] mm "
            f"({pairs}); the range must lie on one side of the projector's focus")
    return SplineBlurCurve(tuple(float(x) for x in d), tuple(float(x) for x in s))
