"""gpc_server: simulator, datasets, run logs, metrics, methods and the `gpc` CLI.

It sits between the HTTP layer (`api/`) and the two engines (`graph/`, `frontend_model/`).
"""

__version__ = "0.1.0"
