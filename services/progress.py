"""Progress bars on a terminal (tqdm), the same everywhere."""

from __future__ import annotations

import shutil


def progress_bar(**kw):
    """A tqdm bar as wide as the terminal -- or 80 x 24 where the terminal says it has no size
    (a pseudo-terminal of 0 x 0, e.g. under ``script``): tqdm hides a bar below the screen's
    last row, and with 0 rows drew nothing at all."""
    from tqdm import tqdm

    size = shutil.get_terminal_size()
    return tqdm(ncols=size.columns, nrows=size.lines, **kw)
