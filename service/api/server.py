"""Serve the app with uvicorn in a background thread (the service keeps the main thread).

::

    with DiagService(zconf, svc_settings) as svc, DiagServiceFacade(svc) as facade:
        with HttpServer(create_app(settings, facade), settings.host, settings.port) as http:
            log.info("dashboard on %s", http.url)
            stop.wait()
"""

from __future__ import annotations

import threading
import time

import uvicorn
from fastapi import FastAPI

__all__ = ["HttpServer"]


class HttpServer:
    """uvicorn serving ``app`` on ``host:port`` in a daemon thread; stops on exit.

    Signal handling stays with the caller (uvicorn installs none off the main thread).
    """

    def __init__(self, app: FastAPI, host: str, port: int, start_timeout_s: float = 20.0) -> None:
        self._server = uvicorn.Server(
            uvicorn.Config(
                app,
                host=host,
                port=port,
                log_level="warning",
                lifespan="on",
                timeout_graceful_shutdown=3,
                server_header=False,  # no "server: uvicorn": nothing to fingerprint
            )
        )
        self._thread = threading.Thread(target=self._server.run, name="http", daemon=True)
        self.host = host
        self.port = port
        self.start_timeout_s = start_timeout_s

    @property
    def url(self) -> str:
        """Base URL of the running server."""
        return f"http://{self.host}:{self.port}"

    def start(self) -> HttpServer:
        """Start serving; returns once the socket is bound and the lifespan ran."""
        self._thread.start()
        deadline = time.monotonic() + self.start_timeout_s
        while not self._server.started:
            if not self._thread.is_alive():
                raise RuntimeError(f"the HTTP server on {self.host}:{self.port} did not start")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"the HTTP server on {self.host}:{self.port} timed out")
            time.sleep(0.02)
        if self.port == 0:  # an ephemeral port: read the bound one
            for srv in self._server.servers:
                for sock in srv.sockets:
                    self.port = int(sock.getsockname()[1])
                    break
        return self

    def stop(self, timeout_s: float = 15.0) -> None:
        """Ask uvicorn to finish (open streams are closed) and wait for it."""
        self._server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def __enter__(self) -> HttpServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
