"""Evaluation code: benchmarks (``marloc bench``), metrics, synthetic scenes, the Map-Free format and the
worker pool's fault hook. It imports the product (``service``, ``reference_cache``); the product never imports it
(an import-linter contract in ``pyproject.toml``)."""
