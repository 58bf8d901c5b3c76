"""The MARLoc localization core: numpy in, numpy out; no HTTP, no storage.

Heavy dependencies (pycolmap, gtsam, onnxruntime) are reached only through ``adapters``.
"""
