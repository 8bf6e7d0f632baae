"""How K visual tokens tile an image: a (rows, cols) grid with rows * cols = K, as square as possible."""

from __future__ import annotations


def token_grid(num_tokens: int) -> tuple[int, int]:
    """(rows, cols) with rows * cols == num_tokens and rows <= cols, rows as large as possible."""
    if not isinstance(num_tokens, int) or isinstance(num_tokens, bool) or num_tokens < 1:
        raise ValueError(f"num_tokens must be a positive integer, got {num_tokens!r}")
    rows = int(num_tokens ** 0.5)
    while num_tokens % rows:
        rows -= 1
    return rows, num_tokens // rows
