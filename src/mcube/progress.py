"""Progress of long jobs, for whoever is listening (the CLI shows it on a terminal).

Library code announces what it starts with :func:`step` ("loading", "smoothing",
"label 12 of 104: liver"); nothing happens unless a caller installed a
listener with :func:`listening`. The listener lives in a context variable,
so concurrent jobs in other threads (a Dask worker, a host application) each
see only their own.
"""
from __future__ import annotations

import contextlib
import contextvars
from typing import Callable, Iterator

_LISTENER: contextvars.ContextVar[Callable[[str], None] | None] = contextvars.ContextVar("mcube_progress",
                                                                                          default=None)


def step(text: str) -> None:
    """Announce the step now starting (a short phrase, no patient data)."""
    listener = _LISTENER.get()
    if listener is not None:
        listener(text)


@contextlib.contextmanager
def listening(callback: Callable[[str], None]) -> Iterator[None]:
    """Send :func:`step` announcements made in this context to ``callback``."""
    token = _LISTENER.set(callback)
    try:
        yield
    finally:
        _LISTENER.reset(token)
