"""File descriptors against what the configuration may hold open: every session and
every connection waiting to start is a socket, and a server that runs out of them fails
everything at once (an outside probe: 1,100 silent connections under `ulimit -n 1024`
took `/healthz`, new WebSocket and TCP sessions down for ~10 s). At start the soft limit
is raised toward the hard one when it is short; if that is not enough, one warning says
what to set."""

from __future__ import annotations

import logging

from gesturestream.server.config import ServerConfig

log = logging.getLogger(__name__)

# Beyond the sockets of sessions and waiting connections: listeners, the inference pipe,
# sink sockets, the model and clip files, the log, the interpreter's own.
FIXED_DESCRIPTORS = 64


def descriptors_needed(config: ServerConfig) -> int:
    return config.max_sessions + config.max_pending_connections + FIXED_DESCRIPTORS


def ensure_descriptors(config: ServerConfig) -> tuple[int, int]:
    """(needed, soft limit now). Raises the soft limit if it is short and the hard one allows."""
    try:
        import resource
    except ImportError:  # not on this platform (Windows): nothing to check
        return descriptors_needed(config), -1
    needed = descriptors_needed(config)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < needed:
        target = needed if hard == resource.RLIM_INFINITY else min(needed, hard)
        if target > soft:
            try:
                resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
                soft = target
            except (ValueError, OSError):
                pass
        if soft < needed:
            log.warning(
                "open files limit %d is under the %d this configuration may need (--max-sessions %d + "
                "--max-pending-connections %d + %d): raise it (ulimit -n %d) or lower those limits",
                soft, needed, config.max_sessions, config.max_pending_connections, FIXED_DESCRIPTORS, needed,
            )  # fmt: skip
    return needed, soft
