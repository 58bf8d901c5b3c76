"""Python client of the marloc localization API (``/v1``), depending on ``requests`` only.

>>> from marloc_client import MarlocClient
>>> c = MarlocClient("http://127.0.0.1:8080", api_key="...")
>>> c.localize({"frames": [...]})           # -> LocalizeResult dict (see openapi.yaml)

Poses in answers are named ``b_from_a`` (x_b = R x_a + t), quaternions [qw, qx, qy, qz], OpenCV camera axes.
"""

from .client import MarlocAPIError, MarlocClient

__all__ = ["MarlocAPIError", "MarlocClient"]
__version__ = "0.1.0"
