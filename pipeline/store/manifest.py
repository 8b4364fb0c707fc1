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
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from kernels.optics import ImageDistanceSweep, StageSweep, Sweep, ThinLens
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


KINDS: dict[str, type[Manifest]] = {
    ImageDistanceManifest.sweep_kind: ImageDistanceManifest,
    StageManifest.sweep_kind: StageManifest,
}


def _infer_kind(frames: list[Any]) -> str:
    first = frames[0] if frames and isinstance(frames[0], dict) else {}
    return "image_distance" if "image_distance_mm" in first else "stage"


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
    if kind not in KINDS:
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
