"""GPC's HTTP API: wire schemas (`schemas.py`), errors (`errors.py`) and, later, the app.

`api.schemas` and `api.errors` are contract leaves that import nothing else of the project.
"""
