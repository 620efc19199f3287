"""One router module per resource; :data:`ROUTERS` is the list :func:`create_app` mounts."""

from insitu.server.routers import (
    diff,
    health,
    jobs,
    learn,
    live,
    meshes,
    objects,
    search,
    spaces,
    versions,
)

PUBLIC = [health.router]
"""Routers without auth."""
ROUTERS = [
    health.info_router,
    spaces.router,
    versions.router,
    jobs.router,
    meshes.router,
    objects.router,
    search.router,
    learn.router,
    diff.router,
    live.router,
    live.sessions_router,
]
"""Routers behind the bearer token."""
SOCKETS = [live.socket_router]
"""WebSocket routers; each checks the bearer token of the handshake itself."""
