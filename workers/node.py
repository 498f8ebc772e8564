"""Where a job runs: the host and, on Ray, the node (several nodes may share one host)."""

from __future__ import annotations

import socket

NODE_ID_CHARS = 12
"""how much of Ray's node id (56 hex characters) is kept: plenty to tell a cluster's nodes apart"""


def node_identity() -> str:
    """``host/node-id-prefix`` inside a Ray worker, ``host`` elsewhere."""
    host = socket.gethostname()
    try:
        import ray

        if ray.is_initialized():
            return f"{host}/{ray.get_runtime_context().get_node_id()[:NODE_ID_CHARS]}"
    except Exception:  # no Ray, or not inside a worker: the host alone
        pass
    return host
