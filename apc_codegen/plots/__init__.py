"""Every figure apc writes. matplotlib is configured here and only here.

The Agg backend renders to files without a display (CI, SSH sessions, Dask workers); every
plotting module takes ``pyplot`` from this package, so it is set before pyplot is imported.
"""

import matplotlib

matplotlib.use("Agg")

from matplotlib import pyplot  # noqa: E402  (after the backend is chosen)

__all__ = ["DPI", "pyplot", "save_figure"]

#: The resolution of every figure apc writes.
DPI = 110


def save_figure(fig, path):
    """Write ``fig`` to ``path`` at :data:`DPI` and close it; returns ``path``."""
    fig.savefig(path, dpi=DPI)
    pyplot.close(fig)
    return path
