"""The fleet service's domain logic, free of any web framework (`api/` is the HTTP shell).

- `service.py`: `FleetService`, every fleet over one store; tokens; restart rebuild;
- `session.py`: `FleetSession`, one fleet's estimator behind a single-writer worker thread;
- `sequencer.py`: per-agent seq numbers, idempotent repeats, the out-of-order window;
- `store.py`: the SQLite (WAL) event log and snapshots;
- `wire.py`: the JSON and msgpack request bodies (the binary scan format);
- `tokens.py`, `metrics.py`, `errors.py`.
"""

from gpc_server.service.errors import ServiceError
from gpc_server.service.service import FleetService, default_method
from gpc_server.service.session import Ack, FleetSession

__all__ = ["Ack", "FleetService", "FleetSession", "ServiceError", "default_method"]
