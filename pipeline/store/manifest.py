"""The acquisition manifest (CONTRACT.md §1, §4-6) as typed objects.

:func:`parse_manifest` validates a manifest once, at the boundary, and returns one
:class:`Manifest` per acquisition kind (the ``sweep`` key). Each kind owns what depends on it:
the frames' focus settings, the unit of depth, the working range, the optics and the sweep
geometry of :mod:`kernels.optics`, and the method ``dfd depth`` uses by default. Nothing else in
the pipeline branches on the kind; a new kind is one more class in :data:`KINDS`.

Unknown keys are kept (CONTRACT §1): :attr:`Manifest.data` is the validated JSON object with
the defaults filled in, and it is what stores record.
"""

from __future__ import annotations

import copy
import math
import os
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from kernels.optics import (
    FOCUS_SIDES,
    FocusedLens,
    ImageDistanceSweep,
    StageSweep,
    Sweep,
    ThinLens,
)
from kernels.structured_light.reference import ORIENTATIONS, StripePattern
from pipeline.errors import InputError, optics_errors

FORMAT = "dfd-acquisition/1"


def number(value: Any, where: str, positive: bool = False) -> float:
    """A finite JSON number (not a bool), positive if asked."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(where, f"must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise InputError(where, f"must be finite, got {value!r}")
    if positive and value <= 0:
        raise InputError(where, f"must be positive, got {value!r}")
    return value


def value_range(value: Any, where: str, positive: bool) -> tuple[float, float]:
    """A ``[min, max]`` pair with ``min < max``."""
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise InputError(where, f"must be [min, max], got {value!r}")
    lo, hi = (number(v, f"{where}[{i}]", positive) for i, v in enumerate(value))
    if not lo < hi:
        raise InputError(where, f"inverted or empty range [{lo}, {hi}]: min must be < max")
    return lo, hi


def _strictly_monotonic(values: list[float], key: str, where: str) -> None:
    steps = np.diff(values)
    for k, step in enumerate(steps):
        if step == 0:
            raise InputError(f"{where}: frames[{k + 1}].{key}",
                             f"repeats frames[{k}] ({values[k]})")
    if np.any(steps > 0) and np.any(steps < 0):
        k = int(np.argmax(np.sign(steps) != np.sign(steps[0]))) + 1
        raise InputError(f"{where}: frames[{k}].{key}", "focus settings are not monotonic")


@dataclass(frozen=True)
class Optics:
    """The ``optics`` object; every field optional, each kind says which it needs."""

    focal_length_mm: float | None = None
    lens_radius_mm: float | None = None
    rho_px_per_mm: float | None = None
    pixel_size_mm: float | None = None
    magnification: float | None = None

    FIELDS: ClassVar[tuple[str, ...]] = ("focal_length_mm", "lens_radius_mm", "rho_px_per_mm",
                                         "pixel_size_mm", "magnification")

    @classmethod
    def parse(cls, raw: Any, where: str, required: tuple[str, ...] = ()) -> Optics:
        if not isinstance(raw, dict):
            raise InputError(f"{where}: optics", "must be an object")
        values = {}
        for name in cls.FIELDS:
            if name in raw or name in required:
                values[name] = number(raw.get(name), f"{where}: optics.{name}", positive=True)
        return cls(**values)

    def thin_lens(self) -> ThinLens:
        """The lens of Eq. 14-15; every one of its three fields must be given."""
        with optics_errors():
            return ThinLens(*(self._need(n) for n in ("focal_length_mm", "lens_radius_mm",
                                                      "rho_px_per_mm")))

    def object_pixel_mm(self) -> float | None:
        """Lateral size of a pixel on the object, when the pixel size is known."""
        if self.pixel_size_mm is None:
            return None
        return self.pixel_size_mm / (self.magnification or 1.0)

    def _need(self, name: str) -> float:
        value = getattr(self, name)
        if value is None:
            raise InputError(f"optics.{name}", "missing")
        return value


@dataclass(frozen=True)
class Manifest(ABC):
    """What every acquisition kind has: its frames' files, optional optics, and the JSON."""

    files: tuple[str, ...]
    optics: Optics | None
    data: Mapping[str, Any]

    sweep_kind: ClassVar[str]
    min_frames: ClassVar[int] = 2
    # True: ``depth`` is a distance from the camera in mm (nearer is higher on a surface);
    # False: it is the in-focus stage position (higher points focus at larger z)
    depth_is_distance: ClassVar[bool] = True

    @property
    def n_frames(self) -> int:
        return len(self.files)

    def to_json(self) -> dict[str, Any]:
        """The validated manifest as stored in the store's attributes."""
        return copy.deepcopy(dict(self.data))

    def first_frames(self, n: int) -> Manifest:
        """The manifest of an acquisition that stopped after its first ``n`` frames."""
        data = self.to_json()
        data["frames"] = data["frames"][:n]
        return parse_manifest(data, "manifest")

    # --- what each kind answers -----------------------------------------------------------

    @classmethod
    @abstractmethod
    def parse(cls, m: dict[str, Any], files: tuple[str, ...], where: str) -> Manifest:
        """Validate the kind's own keys of ``m`` (filling defaults in place)."""

    @property
    @abstractmethod
    def depth_unit(self) -> str:
        """The unit of the store's ``depth``."""

    @abstractmethod
    def z_scale(self) -> tuple[float, str]:
        """Spacing and unit of the stack axis, for the OME-NGFF metadata of ``frames``."""

    @abstractmethod
    def default_method(self, blur_slope: float | None = None) -> str:
        """The ``dfd depth`` method that gives a good result with no options (CONTRACT §3)."""

    @property
    def declared_range(self) -> tuple[float, float] | None:
        """The working range the manifest states, if it states one."""
        return None

    def auxiliary_images(self) -> dict[str, tuple[tuple[str, str], ...]]:
        """Images beside the frames that ingest stores as arrays: array name → ``(field, file)``
        for each of its frames (the field names the manifest entry in errors)."""
        return {}


@dataclass(frozen=True)
class FocusSweep(Manifest):
    """A defocus stack: frames of one scene at monotonic focus settings (CONTRACT §1)."""

    positions: tuple[float, ...]  # each frame's focus setting, in the sweep's own coordinate

    position_key: ClassVar[str]

    def focus_positions(self) -> np.ndarray:
        """Each frame's focus setting: ``image_distance_mm`` or ``stage_z``."""
        return np.asarray(self.positions, dtype=np.float64)

    def z_scale(self) -> tuple[float, str]:
        """Mean step of the focus settings, in their unit (mm of ``v``, or ``z_unit``)."""
        steps = np.abs(np.diff(self.positions))
        unit = "mm" if self.position_key == "image_distance_mm" else self.depth_unit
        return (float(np.mean(steps)) if steps.size else 1.0), unit

    @abstractmethod
    def is_calibrated(self, blur_slope: float | None = None) -> bool:
        """Whether blur turns into depth without estimating anything from the stack."""

    @abstractmethod
    def sweep(self, blur_slope: float | None = None, blur_floor: float = 0.0) -> Sweep:
        """The sweep geometry of :mod:`kernels.optics`."""

    @abstractmethod
    def working_range(self, sweep: Sweep | None = None) -> tuple[float, float]:
        """The manifest's working range, or the sweep's focus range widened by half a step."""

    def check_range(self, rng: tuple[float, float], where: str) -> tuple[float, float]:
        """A working range given on the command line, checked against this kind's units."""
        return rng

    def default_method(self, blur_slope: float | None = None) -> str:
        return "geometric" if self.is_calibrated(blur_slope) else "dff"

    def focus_depths(self) -> np.ndarray:
        """The depth in focus in each frame, in the unit of ``depth``."""
        return self.sweep().focus_depths()

    @staticmethod
    def _widened(focus: np.ndarray) -> tuple[float, float]:
        focus = np.sort(focus)
        half = 0.5 * float(np.mean(np.diff(focus)))
        return float(focus[0] - half), float(focus[-1] + half)

    @classmethod
    def _parse_positions(cls, frames: list[Any], where: str, positive: bool) -> tuple[float, ...]:
        key = cls.position_key
        for k, fr in enumerate(frames):
            if key not in fr:
                raise InputError(f"{where}: frames[{k}].{key}",
                                 f"missing (sweep is {cls.sweep_kind!r})")
            fr[key] = number(fr[key], f"{where}: frames[{k}].{key}", positive=positive)
        values = [fr[key] for fr in frames]
        _strictly_monotonic(values, key, where)
        return tuple(values)


@dataclass(frozen=True)
class ImageDistanceManifest(FocusSweep):
    """The sensor or lens moves: each frame has its image distance ``v`` (the paper's sweep)."""

    depth_range_mm: tuple[float, float] | None = None

    sweep_kind: ClassVar[str] = "image_distance"
    position_key: ClassVar[str] = "image_distance_mm"

    @property
    def depth_unit(self) -> str:
        return "mm"

    @property
    def lens(self) -> ThinLens:
        assert self.optics is not None  # required by parse
        return self.optics.thin_lens()

    def is_calibrated(self, blur_slope: float | None = None) -> bool:
        return True

    def sweep(self, blur_slope: float | None = None, blur_floor: float = 0.0) -> Sweep:
        with optics_errors():
            return ImageDistanceSweep(self.lens, self.positions)

    def working_range(self, sweep: Sweep | None = None) -> tuple[float, float]:
        if self.depth_range_mm is not None:
            return self.depth_range_mm
        return self._widened((sweep or self.sweep()).focus_depths())

    @property
    def declared_range(self) -> tuple[float, float] | None:
        return self.depth_range_mm

    def check_range(self, rng: tuple[float, float], where: str) -> tuple[float, float]:
        """Object distances in mm, beyond the focal length (nearer objects form no image)."""
        f = self.lens.focal_length_mm
        if not rng[0] > f:
            raise InputError(where, f"object distances must lie beyond the focal length "
                                    f"({f} mm), got {list(rng)}")
        return rng

    @classmethod
    def parse(cls, m: dict[str, Any], files: tuple[str, ...], where: str) -> Manifest:
        positions = cls._parse_positions(m["frames"], where, positive=True)
        if not isinstance(m.get("optics"), dict):
            raise InputError(f"{where}: optics", "required for an image-distance sweep")
        optics = Optics.parse(m["optics"], where, ("focal_length_mm", "lens_radius_mm",
                                                    "rho_px_per_mm"))
        m["optics"].update({k: v for k, v in vars(optics).items() if v is not None})
        rng = None
        if "depth_range_mm" in m:
            rng = value_range(m["depth_range_mm"], f"{where}: depth_range_mm", True)
            m["depth_range_mm"] = list(rng)
        return cls(files, optics, m, positions, rng)


@dataclass(frozen=True)
class StageManifest(FocusSweep):
    """The object moves, the optics stay (most microscope stacks): each frame has ``stage_z``.

    Depth is the in-focus stage position in ``z_unit``. ``blur_slope_px`` (px of blur per
    z-unit) makes the stack calibrated for the geometric method.
    """

    z_unit: str = "frame"
    z_range: tuple[float, float] | None = None
    blur_slope_px: float | None = None

    sweep_kind: ClassVar[str] = "stage"
    position_key: ClassVar[str] = "stage_z"
    depth_is_distance: ClassVar[bool] = False

    @property
    def depth_unit(self) -> str:
        return self.z_unit

    def is_calibrated(self, blur_slope: float | None = None) -> bool:
        return blur_slope is not None or self.blur_slope_px is not None

    def sweep(self, blur_slope: float | None = None, blur_floor: float = 0.0) -> Sweep:
        """``blur_slope`` (px per z-unit) overrides the manifest's."""
        slope = blur_slope if blur_slope is not None else self.blur_slope_px
        if slope is None:
            raise InputError("blur_slope", "uncalibrated stage sweep: give --blur-slope "
                                           "(px of blur per z-unit), or let --method "
                                           "geometric calibrate it, or use --method dff")
        with optics_errors():
            return StageSweep(self.positions, float(slope), blur_floor, self.z_unit)

    def working_range(self, sweep: Sweep | None = None) -> tuple[float, float]:
        if self.z_range is not None:
            return self.z_range
        return self._widened(self.focus_positions())

    @property
    def declared_range(self) -> tuple[float, float] | None:
        return self.z_range

    def focus_depths(self) -> np.ndarray:
        return self.focus_positions()

    @classmethod
    def parse(cls, m: dict[str, Any], files: tuple[str, ...], where: str) -> Manifest:
        positions = cls._parse_positions(m["frames"], where, positive=False)
        optics = Optics.parse(m["optics"], where) if "optics" in m else None
        if optics is not None:
            m["optics"].update({k: v for k, v in vars(optics).items() if v is not None})
        m.setdefault("z_unit", "frame")
        if not isinstance(m["z_unit"], str):
            raise InputError(f"{where}: z_unit", "must be a string")
        z_range = None
        if "z_range" in m:
            z_range = value_range(m["z_range"], f"{where}: z_range", False)
            m["z_range"] = list(z_range)
        slope = None
        if "blur_slope_px" in m:
            slope = m["blur_slope_px"] = number(m["blur_slope_px"], f"{where}: blur_slope_px",
                                                True)
        return cls(files, optics, m, positions, m["z_unit"], z_range, slope)


@dataclass(frozen=True)
class SingleManifest(Manifest):
    """One photograph (CONTRACT §4, seed 001): ``"sweep": "single"`` and exactly one frame.

    ``optics`` may hold ``focal_length_mm``, ``f_number`` or ``lens_radius_mm``,
    ``pixel_size_mm`` or ``rho_px_per_mm``, ``focus_distance_mm`` (and, to be checked against
    them, ``image_distance_mm`` and ``magnification``); given in full they make a
    :class:`kernels.optics.FocusedLens`, and values that contradict each other are an error.
    With the lens and ``focus_side`` (``"near"`` or ``"far"``) depth is the object distance
    in mm; otherwise it is the blur itself, in ``blur_px``.
    """

    lens: FocusedLens | None = None
    focus_side: str | None = None

    sweep_kind: ClassVar[str] = "single"
    min_frames: ClassVar[int] = 1
    LENS_FIELDS: ClassVar[tuple[str, ...]] = (
        "focal_length_mm", "f_number", "lens_radius_mm", "pixel_size_mm", "rho_px_per_mm",
        "focus_distance_mm", "image_distance_mm", "magnification")

    @property
    def depth_unit(self) -> str:
        return "mm" if self.metric else "blur_px"

    @property
    def metric(self) -> bool:
        """Whether blur turns into an object distance (the lens and the side are known)."""
        return self.lens is not None and self.focus_side is not None

    def z_scale(self) -> tuple[float, str]:
        return 1.0, "frame"

    def default_method(self, blur_slope: float | None = None) -> str:
        return "defocus-map"

    @classmethod
    def parse(cls, m: dict[str, Any], files: tuple[str, ...], where: str) -> Manifest:
        if len(files) != 1:
            raise InputError(f"{where}: frames", 'a single-image dump ("sweep": "single") '
                                                 f"holds exactly one frame, got {len(files)}")
        side = m.get("focus_side")
        if side is not None and side not in FOCUS_SIDES:
            raise InputError(f"{where}: focus_side",
                             f'must be "near" or "far" (or absent: unknown), got {side!r}')
        optics, lens = None, None
        if "optics" in m:
            raw = m["optics"]
            if not isinstance(raw, dict):
                raise InputError(f"{where}: optics", "must be an object")
            given = {k: number(raw[k], f"{where}: optics.{k}", positive=True)
                     for k in cls.LENS_FIELDS if k in raw}
            raw.update(given)
            optics = Optics.parse(raw, where)
            try:
                lens = cls._lens(given, where, side)
            except InputError as e:  # name the manifest, as every other field does
                if e.where.startswith(f"{where}: "):
                    raise
                raise InputError(f"{where}: {e.where}", e.message) from None
        if "depth_range_mm" in m:
            lo, hi = value_range(m["depth_range_mm"], f"{where}: depth_range_mm", True)
            focus = lens.focus_distance_mm if lens is not None else None
            if focus is not None and side == "far" and lo < focus * (1 - 1e-9):
                raise InputError(f"{where}: depth_range_mm",
                                 f"[{lo:g}, {hi:g}] mm reaches nearer than the focus distance "
                                 f"{focus:g} mm, but focus_side \"far\" puts everything at "
                                 "or beyond it")
            if focus is not None and side == "near" and hi > focus * (1 + 1e-9):
                raise InputError(f"{where}: depth_range_mm",
                                 f"[{lo:g}, {hi:g}] mm reaches beyond the focus distance "
                                 f"{focus:g} mm, but focus_side \"near\" puts everything at "
                                 "or before it")
        return cls(files, optics, m, lens, side)

    @staticmethod
    def _lens(given: dict[str, float], where: str, side: str | None) -> FocusedLens | None:
        """The lens, when the optics say enough; an error when they contradict each other,
        or when ``focus_side`` asks for metric depth and a value is missing."""
        needs = [("focal_length_mm",), ("focus_distance_mm",), ("f_number", "lens_radius_mm"),
                 ("pixel_size_mm", "rho_px_per_mm")]
        missing = [" or ".join(n) for n in needs if not any(k in given for k in n)]
        if missing:
            if side is not None and len(missing) < len(needs):
                raise InputError(f"{where}: optics.{missing[0].split(' or ')[0]}",
                                 f"missing: metric depth (focus_side {side!r}) needs "
                                 f"{', '.join(missing)}")
            return None
        with optics_errors():
            return FocusedLens.from_optics(
                given["focal_length_mm"], given["focus_distance_mm"],
                **{k: given.get(k) for k in ("f_number", "lens_radius_mm", "pixel_size_mm",
                                             "rho_px_per_mm", "image_distance_mm",
                                             "magnification")})


VIEW_NAMES = ("left", "center", "right")


@dataclass(frozen=True)
class StereoGeometry:
    """``stereo``: the baseline between neighbouring views and the focal length in pixels."""

    baseline_mm: float
    focal_length_px: float


@dataclass(frozen=True)
class ViewsManifest(Manifest):
    """Left, centre and right views of one scene, for one or more focus groups (CONTRACT §6).

    ``views[k]`` is frame ``k``'s ``(view, group)``. Depth is in mm when ``stereo`` is given
    (``f·B/d``), otherwise only the disparity exists (unit ``px``).
    """

    views: tuple[tuple[str, int], ...]
    stereo: StereoGeometry | None = None
    disparity_range_px: tuple[float, float] | None = None
    group_focus_mm: tuple[tuple[int, float], ...] = ()

    sweep_kind: ClassVar[str] = "views"
    min_frames: ClassVar[int] = 1  # parse names the missing view instead

    @property
    def depth_unit(self) -> str:
        return "mm" if self.stereo is not None else "px"

    @property
    def groups(self) -> tuple[int, ...]:
        return tuple(sorted({g for _, g in self.views}))

    def frame_of(self, group: int, view: str) -> int:
        """The index of ``view`` of ``group`` among the frames."""
        return self.views.index((view, group))

    def z_scale(self) -> tuple[float, str]:
        return 1.0, "frame"

    def default_method(self, blur_slope: float | None = None) -> str:
        return "stereo"

    @classmethod
    def parse(cls, m: dict[str, Any], files: tuple[str, ...], where: str) -> Manifest:
        views = []
        for k, fr in enumerate(m["frames"]):
            view = fr.get("view")
            if view not in VIEW_NAMES:
                raise InputError(f"{where}: frames[{k}].view",
                                 f"must be one of {', '.join(VIEW_NAMES)}, got {view!r}")
            group = fr.setdefault("group", 0)
            if isinstance(group, bool) or not isinstance(group, int) or group < 0:
                raise InputError(f"{where}: frames[{k}].group",
                                 f"must be an integer >= 0, got {group!r}")
            if (view, group) in views:
                raise InputError(f"{where}: frames[{k}]",
                                 f"a second {view} view of group {group}")
            views.append((view, group))
        for group in sorted({g for _, g in views}):
            for view in VIEW_NAMES:
                if (view, group) not in views:
                    raise InputError(f"{where}: frames", f"group {group} has no {view} view")
        stereo = None
        if "stereo" in m:
            raw = m["stereo"]
            if not isinstance(raw, dict):
                raise InputError(f"{where}: stereo", "must be an object")
            stereo = StereoGeometry(*(number(raw.get(k), f"{where}: stereo.{k}", positive=True)
                                      for k in ("baseline_mm", "focal_length_px")))
            raw.update(vars(stereo))
        d_range = None
        if "disparity_range_px" in m:
            d_range = value_range(m["disparity_range_px"], f"{where}: disparity_range_px",
                                  False)
            m["disparity_range_px"] = list(d_range)
        focus = []
        entries = m.get("groups", [])
        if not isinstance(entries, list):
            raise InputError(f"{where}: groups", "must be a list of {\"id\": G, "
                                                 "\"focus_distance_mm\": MM} objects")
        known = sorted({g for _, g in views})
        seen: set[int] = set()
        for k, entry in enumerate(entries):
            if not isinstance(entry, dict) or isinstance(entry.get("id"), bool) \
                    or not isinstance(entry.get("id"), int):
                raise InputError(f"{where}: groups[{k}].id", "must be an integer group id")
            if entry["id"] not in known:
                raise InputError(f"{where}: groups[{k}].id", f"no frame is of group "
                                 f"{entry['id']} (the frames' groups: "
                                 f"{', '.join(map(str, known))})")
            if entry["id"] in seen:
                raise InputError(f"{where}: groups[{k}].id", f"group {entry['id']} is listed "
                                                             "twice")
            seen.add(entry["id"])
            # null: focused at infinity (as `dfd plan` writes it); nothing to check
            if entry.get("focus_distance_mm", None) is not None:
                focus.append((entry["id"], number(entry["focus_distance_mm"],
                                                  f"{where}: groups[{k}].focus_distance_mm",
                                                  positive=True)))
        optics = Optics.parse(m["optics"], where) if "optics" in m else None
        return cls(files, optics, m, tuple(views), stereo, d_range, tuple(focus))


@dataclass(frozen=True)
class CalibrationFrame:
    """A frame of a flat target at a known distance, under the scene's stripe pattern."""

    file: str
    phase_px: float
    depth_mm: float
    orientation: str


@dataclass(frozen=True)
class StructuredManifest(Manifest):
    """Projected stripes (CONTRACT §5, seed 002): frames of the scene under the stripe pattern
    at several phase shifts, optionally a ``flat`` (uniform projector light) and a ``dark``
    (projector off) frame, and ``calibration`` frames of a flat target at known ``depth_mm``.

    ``projector``: ``pattern`` (``"stripes"``), ``period_px`` (at least 3), ``duty`` (default
    ½), ``orientation`` (``"vertical"``, the default, or ``"horizontal"``), as the camera sees
    them. Each frame has its ``phase_px`` (or a top-level ``phases_px`` list gives them all) and
    may override the orientation. Calibration frames need 3 or more distinct depths; their
    ``phase_px`` defaults to 0. The working range is ``depth_range_mm``, else the calibrated
    span. Depth is the object distance in mm. ``optics`` is optional (``pixel_size_mm`` and
    ``magnification`` give meshes their lateral scale).
    """

    pattern: StripePattern | None = None
    phases_px: tuple[float, ...] = ()
    orientations: tuple[str, ...] = ()
    flat: str | None = None
    dark: str | None = None
    calibration: tuple[CalibrationFrame, ...] = ()
    depth_range_mm: tuple[float, float] | None = None

    sweep_kind: ClassVar[str] = "structured"
    min_frames: ClassVar[int] = 1

    @property
    def depth_unit(self) -> str:
        return "mm"

    def z_scale(self) -> tuple[float, str]:
        return 1.0, "frame"

    def default_method(self, blur_slope: float | None = None) -> str:
        return "structured-light"

    @property
    def declared_range(self) -> tuple[float, float] | None:
        return self.depth_range_mm

    def working_range(self) -> tuple[float, float]:
        """``depth_range_mm``, or the span of the calibration depths."""
        if self.depth_range_mm is not None:
            return self.depth_range_mm
        depths = [c.depth_mm for c in self.calibration]
        return min(depths), max(depths)

    def auxiliary_images(self) -> dict[str, tuple[tuple[str, str], ...]]:
        out: dict[str, tuple[tuple[str, str], ...]] = {}
        if self.flat is not None:
            out["structured/flat"] = (("flat", self.flat),)
        if self.dark is not None:
            out["structured/dark"] = (("dark", self.dark),)
        out["structured/calibration"] = tuple((f"calibration[{k}].file", c.file)
                                              for k, c in enumerate(self.calibration))
        return out

    @classmethod
    def parse(cls, m: dict[str, Any], files: tuple[str, ...], where: str) -> Manifest:
        pattern = cls._pattern(m.get("projector"), where)
        frames = m["frames"]
        listed = m.get("phases_px")
        if listed is not None:
            if not isinstance(listed, list) or len(listed) != len(frames):
                count = len(listed) if isinstance(listed, list) else listed
                raise InputError(f"{where}: phases_px", f"{count} phases for {len(frames)} "
                                                        "frames: give one phase per frame")
            for k, fr in enumerate(frames):
                if "phase_px" in fr and fr["phase_px"] != listed[k]:
                    raise InputError(f"{where}: frames[{k}].phase_px",
                                     f"{fr['phase_px']!r} contradicts phases_px[{k}] = "
                                     f"{listed[k]!r}")
                fr["phase_px"] = listed[k]
        phases, orientations = [], []
        for k, fr in enumerate(frames):
            if "phase_px" not in fr:
                raise InputError(f"{where}: frames[{k}].phase_px",
                                 "missing: each frame of a structured-light acquisition needs "
                                 "the phase of its stripes")
            fr["phase_px"] = number(fr["phase_px"], f"{where}: frames[{k}].phase_px")
            phases.append(fr["phase_px"])
            orientations.append(cls._orientation(fr.get("orientation", pattern.orientation),
                                                 f"{where}: frames[{k}].orientation"))
        m["phases_px"] = phases
        images = {}
        for key in ("flat", "dark"):
            if m.get(key) is not None and not isinstance(m[key], str):
                raise InputError(f"{where}: {key}", "must be the name of an image file")
            images[key] = m.get(key)
        calibration = cls._calibration(m.get("calibration"), pattern, where)
        # flat (projector lit) and dark (projector off) are their own images: one file for
        # both, or a stripe or calibration frame as either, leaves nothing to normalise by
        named = {os.path.normpath(f): f"frames[{k}].file" for k, f in enumerate(files)}
        named.update({os.path.normpath(c.file): f"calibration[{k}].file"
                      for k, c in enumerate(calibration)})
        for key in ("flat", "dark"):
            if images[key] is None:
                continue
            other = named.get(os.path.normpath(images[key]))
            if other is not None:
                raise InputError(f"{where}: {key}", f"{images[key]} is also {other}; the {key} "
                                                    "frame must be an image of its own")
            named[os.path.normpath(images[key])] = key
        rng = None
        if "depth_range_mm" in m:
            rng = value_range(m["depth_range_mm"], f"{where}: depth_range_mm", True)
            m["depth_range_mm"] = list(rng)
        optics = Optics.parse(m["optics"], where) if "optics" in m else None  # lateral scale
        return cls(files, optics, m, pattern, tuple(phases), tuple(orientations),
                   images["flat"], images["dark"], calibration, rng)

    @staticmethod
    def _orientation(value: Any, where: str) -> str:
        if value not in ORIENTATIONS:
            raise InputError(where, f"must be one of {', '.join(ORIENTATIONS)}, got {value!r}")
        return value

    @classmethod
    def _pattern(cls, raw: Any, where: str) -> StripePattern:
        if not isinstance(raw, dict):
            raise InputError(f"{where}: projector", "required for a structured-light "
                                                    "acquisition: pattern, period_px, duty, "
                                                    "orientation")
        if raw.setdefault("pattern", "stripes") != "stripes":
            raise InputError(f"{where}: projector.pattern",
                             f'only "stripes" is supported, got {raw["pattern"]!r}')
        if "period_px" not in raw:
            raise InputError(f"{where}: projector.period_px", "missing")
        period = raw["period_px"] = number(raw["period_px"], f"{where}: projector.period_px",
                                           positive=True)
        if period < 3.0:
            raise InputError(f"{where}: projector.period_px",
                             f"must be at least 3 px (a stripe, its gap and their edges), "
                             f"got {period:g}")
        duty = raw["duty"] = number(raw.get("duty", 0.5), f"{where}: projector.duty")
        if not 0.0 < duty < 1.0:
            raise InputError(f"{where}: projector.duty", f"must lie in (0, 1), got {duty:g}")
        orientation = raw["orientation"] = cls._orientation(
            raw.get("orientation", "vertical"), f"{where}: projector.orientation")
        return StripePattern(period, duty, orientation)

    @classmethod
    def _calibration(cls, raw: Any, pattern: StripePattern,
                     where: str) -> tuple[CalibrationFrame, ...]:
        if not raw:
            raise InputError(f"{where}: calibration",
                             "missing: structured light turns blur into depth through frames "
                             "of a flat target at 3 or more known depths (depth_mm)")
        if not isinstance(raw, list):
            raise InputError(f"{where}: calibration", "must be a list of frames")
        out = []
        for k, c in enumerate(raw):
            at = f"{where}: calibration[{k}]"
            if not isinstance(c, dict) or not isinstance(c.get("file"), str):
                raise InputError(f"{at}.file", "missing or not a string")
            if "depth_mm" not in c:
                raise InputError(f"{at}.depth_mm", "missing")
            c["depth_mm"] = number(c["depth_mm"], f"{at}.depth_mm", positive=True)
            c["phase_px"] = number(c.get("phase_px", 0.0), f"{at}.phase_px")
            c["orientation"] = cls._orientation(c.get("orientation", pattern.orientation),
                                                f"{at}.orientation")
            out.append(CalibrationFrame(c["file"], c["phase_px"], c["depth_mm"],
                                        c["orientation"]))
        depths = sorted({c.depth_mm for c in out})
        if len(depths) < 3:
            raise InputError(f"{where}: calibration",
                             f"needs frames at 3 or more distinct depth_mm, got {len(depths)} "
                             f"({', '.join(f'{d:g}' for d in depths)} mm)")
        return tuple(out)


KINDS: dict[str, type[Manifest]] = {
    ImageDistanceManifest.sweep_kind: ImageDistanceManifest,
    StageManifest.sweep_kind: StageManifest,
    SingleManifest.sweep_kind: SingleManifest,
    ViewsManifest.sweep_kind: ViewsManifest,
    StructuredManifest.sweep_kind: StructuredManifest,
}


def _infer_kind(frames: list[Any]) -> str:
    first = frames[0] if frames and isinstance(frames[0], dict) else {}
    if "view" in first:
        return "views"
    if "image_distance_mm" in first:
        return "image_distance"
    if "phase_px" in first:
        return "structured"
    if len(frames) == 1 and "stage_z" not in first:
        return "single"
    return "stage"


def parse_manifest(manifest: Any, where: str = "acquisition.json") -> Manifest:
    """Check a manifest and fill its defaults; an :class:`InputError` names the bad field."""
    if not isinstance(manifest, dict):
        raise InputError(where, "must be a JSON object")
    m = copy.deepcopy(manifest)
    fmt = m.setdefault("format", FORMAT)
    if fmt != FORMAT:
        raise InputError(f"{where}: format", f"unsupported format {fmt!r} (expected {FORMAT!r})")
    frames = m.get("frames")
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{where}: frames", "must be a non-empty list")
    kind = m.setdefault("sweep", _infer_kind(frames))
    if not isinstance(kind, str) or kind not in KINDS:
        raise InputError(f"{where}: sweep", f"must be one of {', '.join(map(repr, KINDS))}, "
                                            f"got {kind!r}")
    cls = KINDS[kind]
    if len(frames) < cls.min_frames:
        raise InputError(f"{where}: frames", "a defocus stack needs at least two frames"
                         if cls.min_frames == 2 else f"needs at least {cls.min_frames} frames")
    for k, fr in enumerate(frames):
        if not isinstance(fr, dict) or not isinstance(fr.get("file"), str):
            raise InputError(f"{where}: frames[{k}].file", "missing or not a string")
    files = tuple(fr["file"] for fr in frames)
    return cls.parse(m, files, where)
