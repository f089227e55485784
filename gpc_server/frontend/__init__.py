"""gpc_server/frontend/: the GPC front-end in the server (training pairs, benchmark, hook)."""
