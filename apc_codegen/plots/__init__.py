"""Every figure apc writes. matplotlib is configured here and only here.

The Agg backend renders to files without a display (CI, SSH sessions, Dask workers); every
plotting module takes ``pyplot`` from this package, so it is set before pyplot is imported.
"""

import matplotlib

matplotlib.use("Agg")

from matplotlib import pyplot  # noqa: E402  (after the backend is chosen)

__all__ = ["pyplot"]
