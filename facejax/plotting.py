"""matplotlib for the PNG figures: the Agg backend, imported on first use.

matplotlib takes a second to import and only the figures need it, so plotting functions call
:func:`pyplot` instead of importing it at the top of their module.
"""

from __future__ import annotations


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (files, no screen)."""
    import matplotlib  # heavy, and only figures need it (see the module docstring)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
