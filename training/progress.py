"""Progress for long phases without a natural count (compiling, evaluating, plotting): a tqdm line that shows the
phase and its elapsed time, refreshed from a background thread while the block runs. Counted loops use tqdm bars
directly."""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Iterator

from tqdm.auto import tqdm

REFRESH_S = 0.5
SHOW_AFTER_S = 2.0  # a phase that ends sooner prints nothing (quick commands and one-line errors stay clean)


@contextlib.contextmanager
def phase(description: str, enabled: bool = True) -> Iterator[None]:
    """``with phase("evaluate"):`` shows ``evaluate: 00:03`` on stderr once the block has run ``SHOW_AFTER_S``,
    ticking until it ends."""
    if not enabled:
        yield
        return
    bar = tqdm(total=None, desc=description, bar_format="{desc}: {elapsed}", leave=True, delay=SHOW_AFTER_S)
    stop = threading.Event()
    started = time.monotonic()

    def tick() -> None:
        while not stop.wait(REFRESH_S):
            if time.monotonic() - started >= SHOW_AFTER_S:
                bar.refresh()

    thread = threading.Thread(target=tick, daemon=True)
    thread.start()
    try:
        yield
    except BaseException:
        bar.leave = False  # the error (or interrupt) line is the last word
        raise
    finally:
        stop.set()
        thread.join()
        bar.close()


def progress_bar(iterable=None, **kwargs) -> tqdm:
    """A tqdm bar that appears only once its work has run ``SHOW_AFTER_S`` (so a command that fails at once
    prints its one error line and nothing else)."""
    kwargs.setdefault("delay", SHOW_AFTER_S)
    return tqdm(iterable, **kwargs)


def first_compiles(items, description: str, enabled: bool = True):
    """Iterate ``items`` (a sized iterable of jitted work units): the first runs under ``phase("compile ...")``
    (it compiles), the rest under a bar that starts after it, so its rate and ETA are those of compiled work."""
    items = list(items)
    if not items:
        return
    with phase(f"{description}: compiling", enabled):
        yield items[0]
    if len(items) > 1:
        yield from progress_bar(items[1:], desc=description, total=len(items) - 1, disable=not enabled)
