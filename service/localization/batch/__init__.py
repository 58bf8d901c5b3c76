"""The batch stage: joint refinement of a batch against its references, fusion of per-reference alignments, and
the bundle adjustment both single-image and batch localization use (``structure``)."""
