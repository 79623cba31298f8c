"""Figure output shared by every plot of the toolkit."""

from __future__ import annotations

import io

from matplotlib.figure import Figure

__all__ = ["png_bytes"]


def png_bytes(fig: Figure, *, dpi: int) -> bytes:
    """The PNG encoding of ``fig`` at ``dpi`` dots per inch (matplotlib's object API: no global state)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()
