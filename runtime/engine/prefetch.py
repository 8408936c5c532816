"""Decode upcoming frames on a small thread pool while the current frame runs inference.

cv2.imdecode releases the GIL, so a couple of worker threads hide JPEG decoding behind the ONNX
Runtime / splatting work of the frame before; results come back in submission order, and a
failed load is returned (not raised) so one bad frame does not stop a batch.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")


@dataclass
class Loaded(Generic[K, V]):
    key: K
    value: V | None
    error: Exception | None
    seconds: float  # time the load took on its worker (not the wait)


def _timed(load: Callable[[K], V], key: K) -> Loaded:
    t0 = time.perf_counter()
    try:
        return Loaded(key, load(key), None, time.perf_counter() - t0)
    except Exception as e:  # noqa: BLE001 - handed back to the caller, who reports it per frame
        return Loaded(key, None, e, time.perf_counter() - t0)


def prefetch(load: Callable[[K], V], keys: Iterable[K], workers: int = 2, ahead: int = 2) -> Iterator[Loaded]:
    """Yield `Loaded(key, load(key) or None, error, seconds)` in order, keeping `ahead` loads in flight.

    `ahead` bounds memory (a 6-camera 1600x900 frame is ~26 MB decoded); workers=0 loads inline.
    """
    keys = iter(keys)
    if workers <= 0:
        for key in keys:
            yield _timed(load, key)
        return
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="gbev-decode") as pool:
        pending: deque[Future] = deque()

        def submit_next() -> None:
            for key in keys:
                pending.append(pool.submit(_timed, load, key))
                return

        for _ in range(max(1, ahead)):
            submit_next()
        try:
            while pending:
                item = pending.popleft().result()
                submit_next()
                yield item
        finally:
            for f in pending:
                f.cancel()
