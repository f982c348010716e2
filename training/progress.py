"""Progress for long phases without a natural count (compiling, evaluating, plotting): a tqdm line that shows the
phase and its elapsed time, refreshed from a background thread while the block runs. Counted loops use tqdm bars
directly."""

from __future__ import annotations

import contextlib
import threading
from typing import Iterator

from tqdm.auto import tqdm

REFRESH_S = 0.5


@contextlib.contextmanager
def phase(description: str, enabled: bool = True) -> Iterator[None]:
    """``with phase("evaluate"):`` shows ``evaluate: 00:03`` on stderr, ticking until the block ends."""
    if not enabled:
        yield
        return
    bar = tqdm(total=None, desc=description, bar_format="{desc}: {elapsed}", leave=True)
    stop = threading.Event()

    def tick() -> None:
        while not stop.wait(REFRESH_S):
            bar.refresh()

    thread = threading.Thread(target=tick, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        bar.refresh()
        bar.close()
