"""Keep long Open3D calls interruptible with Ctrl-C."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

__all__ = ["call_interruptibly"]


def call_interruptibly(fn: Callable[..., Any], *args: Any, poll_s: float = 0.1, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)``, run in a worker thread while the main thread waits for it.

    Open3D's RANSAC releases the GIL but never checks for signals, so called directly a
    RANSAC-50k run (minutes on a scene pair) ignores Ctrl-C until it returns. Waiting in short
    ``join`` steps lets the main thread raise ``KeyboardInterrupt`` at once; the abandoned
    worker (a daemon thread) finishes in the background or dies with the process.
    Off the main thread, where no signal arrives, ``fn`` is called directly.
    """
    if threading.current_thread() is not threading.main_thread():
        return fn(*args, **kwargs)
    box: dict = {}

    def work() -> None:
        try:
            box["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # re-raised in the caller's thread
            box["error"] = exc

    worker = threading.Thread(target=work, name=f"oaaformer-{getattr(fn, '__name__', 'call')}", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(poll_s)
    if "error" in box:
        raise box["error"]
    return box["value"]
