"""Report PNGs of finished checks: rendered off the event loop, a few at once, and cached.

A render takes a few hundred milliseconds of matplotlib. :class:`ReportRenderer` runs them
on a small pool of worker threads (:func:`service.plots.render_check_png` draws on a figure
of its own, so renders do not share state), keeps the last PNGs in an LRU cache (a finished
check's report never changes), renders a check once however many ask for it at the same
time, and refuses with 503 ``busy`` when too many renders wait.
"""

from __future__ import annotations

import asyncio
import threading
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

from .errors import ApiError

__all__ = ["ReportRenderer"]


class ReportRenderer:
    """PNGs by check id, rendered by ``workers`` threads and cached.

    Parameters
    ----------
    workers
        Renders at once (threads of the pool).
    cache_size
        PNGs kept (least recently used out first).
    max_pending
        Renders running or waiting before a new one is refused with 503.
    """

    def __init__(self, workers: int = 2, cache_size: int = 16, max_pending: int = 16) -> None:
        self.workers = workers
        self.cache_size = cache_size
        self.max_pending = max_pending
        self._lock = threading.Lock()
        self._cache: OrderedDict[str, bytes] = OrderedDict()
        self._pending: dict[str, Future[bytes]] = {}
        self._pool: ThreadPoolExecutor | None = None
        self._running = 0
        self.peak_running = 0
        """Most renders seen running at once (a figure for tests and benchmarks)."""
        self.renders = 0
        """Renders done (cache misses)."""
        self.hits = 0
        """Requests answered from the cache or from a render another request started."""

    def cached(self, key: str) -> bytes | None:
        """The cached PNG of ``key``, if any (it becomes the most recently used)."""
        with self._lock:
            png = self._cache.get(key)
            if png is not None:
                self._cache.move_to_end(key)
                self.hits += 1
            return png

    async def png(self, key: str, render: Callable[[], bytes]) -> bytes:
        """The PNG of ``key``: from the cache, from a render under way, or rendered now.

        Raises
        ------
        ApiError
            503 ``busy`` when ``max_pending`` renders are already running or waiting.
        """
        with self._lock:
            png = self._cache.get(key)
            if png is not None:
                self._cache.move_to_end(key)
                self.hits += 1
                return png
            fut = self._pending.get(key)
            if fut is not None:
                self.hits += 1
            else:
                if len(self._pending) >= self.max_pending:
                    raise ApiError(
                        503,
                        "busy",
                        f"{len(self._pending)} reports are being rendered; try again shortly",
                        headers={"Retry-After": "2"},
                    )
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="report")
                fut = self._pool.submit(self._render, key, render)
                self._pending[key] = fut
        # shielded: a client that goes away does not cancel the render others wait for
        return await asyncio.shield(asyncio.wrap_future(fut))

    def _render(self, key: str, render: Callable[[], bytes]) -> bytes:
        with self._lock:
            self._running += 1
            self.peak_running = max(self.peak_running, self._running)
        try:
            png = render()
        except BaseException:
            with self._lock:
                self._running -= 1
                self._pending.pop(key, None)
            raise
        with self._lock:  # cached and no longer pending at once: never a second render
            self._running -= 1
            self._pending.pop(key, None)
            self.renders += 1
            self._cache[key] = png
            self._cache.move_to_end(key)
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return png

    def close(self) -> None:
        """Stop the worker threads (renders under way finish)."""
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
