"""A progress bar on a terminal (tqdm, shown only after a second or so), nothing elsewhere."""
from __future__ import annotations

import sys


def progress_bar(total, quiet=False, unit="snapshot"):
    """Return (update, bar): ``update(n)`` advances it; ``bar.close()`` ends it.
    Both are None when quiet or when stderr is not a terminal."""
    if quiet or not sys.stderr.isatty():
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=total, unit=unit, delay=1.5, file=sys.stderr, dynamic_ncols=True)
    return bar.update, bar
