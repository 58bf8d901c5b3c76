"""Per-source defaults for references whose provider stated no pose uncertainty, and how they are applied.

A reference's stated 1-sigma (:attr:`ReferenceView.position_sigma_m`, :attr:`ReferenceView.orientation_sigma_deg`)
is data: an upload states it, a scene's ``reference_sigmas[.VARIANT].txt`` states it, a Mapillary import states
it from the pose fields it used. A reference that states nothing takes the default of its *source kind*:

- ``upload``: an uploaded reference with nothing stated. Default: none (the reference is taken as exact), so that
  what uploads localized against before sigmas existed keeps localizing the same way. An operator whose uploads
  come from phones sets a default here (e.g. 3 m / 5 degrees).
- ``scene``: a reference of a marloc-queries/1 scene (``marloc cache ingest-scene``, ``marloc-client
  ingest-scene``, ``marloc bench``) whose scene has no ``reference_sigmas.txt``: the dataset's own ground truth
  (motion capture, survey, a dataset's SfM), far more precise than anything a query is localized to. Default:
  none (exact).
- ``mapillary``: a Mapillary image stored without a stated sigma (imported before schema version 2; every import
  since states one, see :mod:`reference_cache.mapillary`). Every such image was imported from Mapillary's
  *computed* (SfM-registered) pose, the only pose the importer accepts: 0.5 m per axis, 1 degree per axis.

A default of ``None`` leaves the field ``None`` (the pose is treated as exact); position and orientation are
defaulted independently. Axes: a default is isotropic (the same on every axis), so it means the same in any frame.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from service.localization.types import ReferenceView

SOURCE_KINDS = ("upload", "scene", "mapillary")
MAPILLARY_COMPUTED_POSITION_SIGMA_M = 0.5  # Mapillary's SfM-registered computed_geometry/computed_altitude
MAPILLARY_COMPUTED_ORIENTATION_SIGMA_DEG = 1.0  # computed_rotation


@dataclass(frozen=True)
class SigmaDefault:
    """The 1-sigma a reference of one source kind takes when it states none: metres / degrees on every axis,
    None = exact (no uncertainty added)."""

    position_sigma_m: float | None = None
    orientation_sigma_deg: float | None = None

    def to_dict(self) -> dict[str, float | None]:
        return {"position_sigma_m": self.position_sigma_m, "orientation_sigma_deg": self.orientation_sigma_deg}


def _default_map() -> dict[str, SigmaDefault]:
    return {
        "upload": SigmaDefault(),
        "scene": SigmaDefault(),
        "mapillary": SigmaDefault(MAPILLARY_COMPUTED_POSITION_SIGMA_M, MAPILLARY_COMPUTED_ORIENTATION_SIGMA_DEG),
    }


@dataclass(frozen=True)
class ReferenceSigmaDefaults:
    """Per source kind (``upload`` | ``scene`` | ``mapillary``) the :class:`SigmaDefault` (module docstring)."""

    by_kind: dict[str, SigmaDefault] = field(default_factory=_default_map)

    def for_kind(self, kind: str) -> SigmaDefault:
        if kind not in SOURCE_KINDS:
            raise ValueError(f"unknown reference source kind {kind!r}; one of {', '.join(SOURCE_KINDS)}")
        return self.by_kind.get(kind, SigmaDefault())

    def to_dict(self) -> dict[str, dict[str, float | None]]:
        return {k: self.for_kind(k).to_dict() for k in SOURCE_KINDS}

    @staticmethod
    def parse(text: str | dict[str, Any] | None) -> ReferenceSigmaDefaults:
        """From JSON (``MARLOC_REFERENCE_SIGMA_DEFAULTS``): ``{"upload": {"position_sigma_m": 3,
        "orientation_sigma_deg": 5}, "scene": null, ...}``; kinds left out keep the built-in default, ``null``
        means exact. Raises ValueError naming the bad entry."""
        if text is None or text == "":
            return ReferenceSigmaDefaults()
        obj = json.loads(text) if isinstance(text, str) else text
        if not isinstance(obj, dict):
            raise ValueError("reference sigma defaults must be a JSON object {kind: {...} | null}")
        out = _default_map()
        for kind, v in obj.items():
            if kind not in SOURCE_KINDS:
                raise ValueError(f"reference sigma defaults: unknown kind {kind!r}; one of {', '.join(SOURCE_KINDS)}")
            if v is None:
                out[kind] = SigmaDefault()
                continue
            if not isinstance(v, dict) or set(v) - {"position_sigma_m", "orientation_sigma_deg"}:
                raise ValueError(
                    f"reference sigma defaults[{kind!r}]: expected {{position_sigma_m, orientation_sigma_deg}}"
                )
            vals = {}
            for name, upper in (("position_sigma_m", 1000.0), ("orientation_sigma_deg", 90.0)):
                x = v.get(name)
                if x is not None and (
                    isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or not 0 <= x <= upper
                ):
                    raise ValueError(f"reference sigma defaults[{kind!r}].{name}: a number in [0, {upper:g}] or null")
                vals[name] = None if x is None else float(x)
            out[kind] = SigmaDefault(**vals)
        return ReferenceSigmaDefaults(out)


def apply_default(view: ReferenceView, default: SigmaDefault) -> ReferenceView:
    """``view`` with its missing sigmas filled from ``default`` (a stated sigma is never changed)."""
    pos, rot = view.position_sigma_m, view.orientation_sigma_deg
    if pos is None and default.position_sigma_m is not None:
        pos = np.full(3, default.position_sigma_m)
    if rot is None and default.orientation_sigma_deg is not None:
        rot = np.full(3, default.orientation_sigma_deg)
    if pos is view.position_sigma_m and rot is view.orientation_sigma_deg:
        return view
    return replace(view, position_sigma_m=pos, orientation_sigma_deg=rot)
