"""Streaming over rows in fixed-size chunks, the one mechanism behind every streamed sum.

A jitted function compiles once per input shape, so every chunk is given the same number of
rows: a short last chunk is padded by repeating its first row (a valid, finite row of the data)
and comes with a 0/1 `mask: (size,)` that the function multiplies into what it sums. A padded
row therefore adds exact zeros, and the sums are those over the real rows alone.
"""

from collections.abc import Callable, Iterable, Iterator, Sequence

import numpy as np

__all__ = ["accumulate", "pad_rows", "row_blocks"]


def pad_rows(arrays: Sequence[np.ndarray], size: int) -> tuple[list[np.ndarray], np.ndarray]:
    """`arrays` (each with the same leading length `n <= size`) padded to `size` rows by
    repeating their first row, and `mask: (size,)` float64, 1 on the `n` real rows."""
    n = len(arrays[0])
    if n < size:
        arrays = [np.concatenate([a, np.repeat(a[:1], size - n, axis=0)]) for a in arrays]
    return list(arrays), (np.arange(size) < n).astype(np.float64)


def row_blocks(n: int, size: int, *arrays: np.ndarray) -> Iterator[tuple[np.ndarray, ...]]:
    """Slices `[lo, lo + size)` of `arrays` along their first axis for `lo = 0, size, ...`, up to `n`."""
    for lo in range(0, n, size):
        yield tuple(a[lo : lo + size] for a in arrays)


def accumulate(fn: Callable, blocks: Iterable[Sequence[np.ndarray]], size: int) -> tuple[list[np.ndarray], int]:
    """Sum `fn(*padded_block, mask)` (a tuple of arrays) over `blocks` of at most `size` rows each
    (padded by `pad_rows`), in float64 in block order. Returns `(sums, rows)`; `sums` is `None`
    when `blocks` is empty."""
    sums, rows = None, 0
    for block in blocks:
        padded, mask = pad_rows(block, size)
        parts = [np.asarray(p) for p in fn(*padded, mask)]
        sums = parts if sums is None else [s + p for s, p in zip(sums, parts, strict=True)]
        rows += len(block[0])
    return sums, rows
