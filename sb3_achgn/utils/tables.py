"""Markdown tables of the reports, from pandas DataFrames (``DataFrame.to_markdown``, through tabulate)."""

from __future__ import annotations

from collections.abc import Sequence

import pandas as pd


def markdown_table(frame: pd.DataFrame, index: bool = False, align: Sequence[str] | None = None) -> str:
    """``frame`` as a GitHub Markdown table, its cells as they are (no number parsing: ``"1.50"`` stays ``1.50``).

    :param index: whether the index is the first column.
    :param align: ``"left"`` / ``"right"`` / ``"center"`` per column (the index first, where shown); None: left.
    """
    columns = len(frame.columns) + int(index)
    align = tuple(align) if align is not None else ("left",) * columns
    if len(align) != columns:
        raise ValueError(f"align gives {len(align)} alignments for {columns} columns")
    if index:
        frame = frame.rename_axis(frame.index.name or "")
    return frame.to_markdown(index=index, colalign=align, disable_numparse=True) + "\n"
