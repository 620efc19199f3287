"""The HTTP API over the store, search and in-situ learning (FastAPI, run by uvicorn).

``insitu serve`` runs it; :func:`create_app` builds it (tests inject an encoder). Layout:
``settings`` (``INSITU_*`` environment), ``auth`` (bearer token), ``errors`` (the one
error-to-HTTP mapping), ``archive`` / ``uploads`` (safe capture uploads), ``jobs``
(background processing), ``labels`` (user actions on objects), ``scenes`` (open versions),
``routers/`` (one module per resource), ``schemas`` (request / response bodies).
"""

from insitu.server.app import create_app
from insitu.server.settings import API_PREFIX, DEFAULT_PORT, ServerSettings, bind_warning

__all__ = ["API_PREFIX", "DEFAULT_PORT", "ServerSettings", "bind_warning", "create_app"]
