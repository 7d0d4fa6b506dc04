"""Figures without pyplot: no backend is chosen and no global figure state is touched."""

from __future__ import annotations


def subplots(*args, figsize=None, **kwargs):
    """``(fig, axes)`` like ``matplotlib.pyplot.subplots``, on a :class:`matplotlib.figure.Figure`
    that belongs to no window (``fig.savefig`` renders it with Agg)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kwargs)
