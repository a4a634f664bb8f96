"""The REST API and dashboard of the diagnostics service (FastAPI): HTTP only.

:func:`create_app` builds the app in front of any :class:`~service.port.ServicePort`.
"""

from .app import create_app

__all__ = ["create_app"]
