"""The marloc HTTP API (``/v1``): FastAPI app, worker pool, job store, auth, metrics, problem details.

Start it with ``marloc serve`` (see :mod:`service.api.cli`) or build it in-process with
:func:`service.api.app.create_app`. The contract is ``openapi.yaml`` at the top of the repository; it is
generated
from this package (``python -m service.api.openapi --write``) and a test asserts the two never drift.
"""

API_VERSION = "v1"
