"""Strict typed configs for pipeline stages.

Every stage config derives from :class:`StageConfig`: a frozen pydantic model whose unknown keys are errors
(``extra="forbid"``), so a typo in a config file fails loudly instead of being ignored.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from pydantic import BaseModel, ConfigDict


class StageConfig(BaseModel):
    """Base of all stage configs: unknown keys raise, values are validated, instances are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible dict of the config in force."""
        return self.model_dump(mode="json")

    def config_hash(self) -> str:
        """Stable sha256 (first 16 hex digits) of the canonical JSON of this config."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def merged(self, overrides: dict[str, Any] | None) -> StageConfig:
        """A copy with ``overrides`` merged in recursively (nested dicts merge into nested configs).

        Unknown keys anywhere in ``overrides`` raise ``pydantic.ValidationError``.
        """
        if not overrides:
            return self
        return type(self).model_validate(_deep_merge(self.to_dict(), overrides))


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out
