"""Single-image localization: the localizer (``localizer``), its structure from the references (``structure``)
and its reference pairs (``pairs``)."""
