"""A generator run ahead of its consumer in a thread of its own: the depth frames' observations and the rig
pipeline's stages (reading, silhouettes, carving) overlap with the fit this way.

The standard library's threads and a bounded queue, joined by hand: no library runs one generator ahead of another.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator

__all__ = ["ahead"]

_END = object()


def ahead(items: Iterable, size: int, *, name: str, work: Callable | None = None) -> Iterator:
    """The items of ``items`` (each passed through ``work`` when given), produced in a thread named ``name`` at
    most ``size`` ahead of the consumer (a bounded queue).

    An error there (in ``items`` or ``work``) is raised here, at the item it came with. Closing this generator
    stops the thread, which then closes ``items`` (a generator: so a chain of these stops stage by stage, each
    closed by the one thread that iterates it).
    """
    stop = threading.Event()
    box: queue.Queue = queue.Queue(maxsize=size)

    def put(value) -> bool:
        while not stop.is_set():
            try:
                box.put(value, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def run():
        try:
            for item in items:
                if not put(item if work is None else work(item)):
                    return
        except BaseException as exc:  # handed to the consumer, raised there
            put(exc)
            return
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()
        put(_END)

    worker = threading.Thread(target=run, name=name, daemon=True)
    worker.start()
    try:
        while True:
            item = box.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        worker.join(timeout=5.0)
