"""The claim gates and their config: when a batch alignment or a frame is claimed (``claim``, ``batch``), whether
its geometry is degenerate (``degeneracy``), and ``GateConfig`` (``config``)."""
