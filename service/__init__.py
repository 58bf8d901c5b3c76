"""marloc: map-free visual positioning service (MARLoc)."""

__version__ = "0.1.0"
