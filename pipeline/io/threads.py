"""Background threads joined to the calling thread by bounded queues (memory does not grow with the input).

``prefetch``: a producer thread runs an iterator ahead of the consumer (decode overlaps the work).
``Prefetched``: a sized iterable read ahead by ``prefetch`` each time it is iterated, for loops that need
``len`` (``train_one_epoch``); ``close()`` (or leaving its ``with`` block) stops the thread of the iteration.
``Worker``: a consumer thread applies a function to the items the caller ``put``s (encode overlaps the work).
Either way the thread's first exception is re-raised in the calling thread, and stopping early never hangs
on a full queue.
"""
from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator

_END = object()
_POLL = 0.1  # seconds between looks at the stop condition while a queue is full


def _offer(q: queue.Queue, item, give_up: Callable[[], bool]) -> bool:
    """Put ``item`` into ``q``, waiting while it is full; False (not put) once ``give_up()`` is true."""
    while not give_up():
        try:
            q.put(item, timeout=_POLL)
            return True
        except queue.Full:
            continue
    return False


def _drain(q: queue.Queue) -> None:
    try:
        while True:
            q.get_nowait()
    except queue.Empty:
        pass


def prefetch(items: Iterable, depth: int, name: str = "siamdepth-prefetch") -> Iterator:
    """Iterate ``items`` in a background thread through a queue of at most ``depth`` items.

    Exceptions raised by the producer are re-raised in the consumer; closing the generator stops the
    producer (and closes the iterator, in the producer's thread, when it has ``close``).
    """
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def produce() -> None:
        it = None
        try:
            it = iter(items)
            for x in it:
                if not _offer(q, (None, x), stop.is_set):
                    return
            _offer(q, (None, _END), stop.is_set)
        except BaseException as e:  # handed to the consumer
            _offer(q, (e, None), stop.is_set)
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    t = threading.Thread(target=produce, name=name, daemon=True)
    t.start()
    try:
        while True:
            err, x = q.get()
            if err is not None:
                raise err
            if x is _END:
                return
            yield x
    finally:
        stop.set()
        t.join()


class Prefetched:
    """``items`` (sized, re-iterable) read ahead through ``prefetch`` with at most ``depth`` items queued: the same
    items in the same order, and ``len`` is theirs. Iterating again, ``close()`` or leaving the ``with`` block
    stops the producer thread of the previous iteration (and joins it), however the loop ended."""

    def __init__(self, items, depth: int, name: str = "siamdepth-prefetch"):
        self.items, self.depth, self.name = items, depth, name
        self._gen = None

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self) -> Iterator:
        self.close()
        self._gen = prefetch(self.items, self.depth, self.name)
        return self._gen

    def close(self) -> None:
        gen, self._gen = self._gen, None
        if gen is not None:
            gen.close()

    def __enter__(self) -> Prefetched:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Worker:
    """A thread consuming items from a bounded queue; its first exception is re-raised by ``put``/``close``."""

    def __init__(self, fn: Callable[[object], None], depth: int, name: str):
        self.fn, self.q = fn, queue.Queue(maxsize=depth)
        self.error: BaseException | None = None
        self.abort = threading.Event()
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            item = self.q.get()
            if item is _END or self.abort.is_set():
                return
            try:
                self.fn(item)
            except BaseException as e:  # handed to the producer
                self.error = e
                self.abort.set()
                _drain(self.q)
                return

    def _raise(self) -> bool:
        if self.error is not None:
            raise self.error
        return False

    def put(self, item) -> None:
        _offer(self.q, item, self._raise)

    def close(self, abort: bool = False) -> None:
        if abort:
            self.abort.set()
            _drain(self.q)
        while self.thread.is_alive():
            try:
                self.q.put(_END, timeout=_POLL)
                break
            except queue.Full:
                if self.abort.is_set():
                    _drain(self.q)
        self.thread.join()
        if not abort:
            self._raise()
