"""The REST API and dashboard of the diagnostics service (FastAPI).

:func:`create_app` builds the app around any :class:`ServiceFacade`; the Zenoh
service is adapted to it by :class:`~service.api.facade.DiagServiceFacade`.
"""

from .app import create_app
from .facade import ServiceFacade

__all__ = ["create_app", "ServiceFacade"]
