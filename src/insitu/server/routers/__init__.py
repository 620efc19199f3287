"""One router module per resource; :data:`ROUTERS` is the list :func:`create_app` mounts."""

from insitu.server.routers import (
    diff,
    health,
    jobs,
    learn,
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
]
"""Routers behind the bearer token."""
