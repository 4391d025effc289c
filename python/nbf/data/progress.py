"""Progress reporting without a hard dependency: tqdm when installed, else a plain stderr
line at most once a second."""

from __future__ import annotations

import sys
import time
from typing import Callable, Iterable, Iterator, Optional, TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], total: Optional[int] = None, desc: str = "",
             enabled: bool = True, count: Optional[Callable[[T], int]] = None,
             initial: int = 0) -> Iterator[T]:
    """Yield ``items``, reporting progress towards ``total``. Each item counts 1, or
    ``count(item)`` (e.g. the images in a written shard); ``initial`` is work already done
    (a resumed job)."""
    if not enabled:
        yield from items
        return
    weight = count or (lambda item: 1)
    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    if tqdm is not None:
        with tqdm(total=total, initial=initial, desc=desc, file=sys.stderr) as bar:
            for item in items:
                yield item
                bar.update(weight(item))
        return
    start = last = time.monotonic()
    done = initial
    for item in items:
        yield item
        done += weight(item)
        now = time.monotonic()
        if now - last >= 1.0 or done == total:
            rate = (done - initial) / max(now - start, 1e-9)
            of = f"/{total}" if total else ""
            sys.stderr.write(f"\r{desc} {done}{of} ({rate:.1f}/s)")
            sys.stderr.flush()
            last = now
    sys.stderr.write("\n")
