"""Ray, for the commands that can run on a cluster (``--backend ray``).

Ray is an optional dependency (``pip install 'stablenode-policy[ray]'``); only the commands
that are asked for it import it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

__all__ = ["ray_session"]


@contextlib.contextmanager
def ray_session(address: str | None, num_cpus: int) -> Iterator[Any]:
    """``ray`` with a connection for the duration: joins ``address`` (``"auto"``,
    ``"HOST:PORT"``) or, for ``None``, starts a local instance with ``num_cpus`` CPUs on the
    loopback interface. An already initialized Ray is used as it is and left running; what
    this starts, it shuts down.

    Raises:
        ImportError: Ray is not installed (the message gives the install command).
    """
    try:
        import ray
    except ImportError as e:
        raise ImportError("--backend ray needs Ray: pip install 'stablenode-policy[ray]'") from e
    if ray.is_initialized():
        yield ray
        return
    kwargs: dict[str, Any] = {
        "include_dashboard": False,
        "log_to_driver": False,
        "configure_logging": False,
    }
    if address is None:
        kwargs |= {"num_cpus": num_cpus, "_node_ip_address": "127.0.0.1"}
        # Ray runs its workers at nice 15 by default; here they do all the work, as the local
        # worker processes do at this process's priority, so they keep it (read by the raylet
        # this starts; a cluster's own setting is left alone).
        os.environ.setdefault("RAY_worker_niceness", "0")
    else:
        kwargs["address"] = address
    ray.init(**kwargs)
    try:
        yield ray
    finally:
        ray.shutdown()
