"""Writing figures: the image formats, and each figure saved atomically in each of them."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..errors import BipOptError
from ..io import publish

FORMATS = ("png", "svg", "pdf", "eps", "ps")


def save_figure(fig: Figure, path: Path) -> Path:
    """Save atomically (temporary file, then os.replace): no half-written plot on Ctrl-C."""
    FigureCanvasAgg(fig)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        fig.savefig(tmp, format=path.suffix[1:], dpi=100)
        publish(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def save_all(fig, out_dir: Path, stem: str, formats) -> list[Path]:
    """``fig`` as ``out_dir/<stem>.<format>`` in each of ``formats``, each atomically."""
    return [save_figure(fig, out_dir / f"{stem}.{ext}") for ext in formats]


def check_formats(formats) -> tuple:
    """Normalized image formats ("png", ".SVG" -> "svg"); BipOptError for an unknown one."""
    formats = tuple(f.lower().lstrip(".") for f in ([formats] if isinstance(formats, str) else formats))
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise BipOptError(f"plot formats {list(bad) or '[]'} not supported; choose among {', '.join(FORMATS)}")
    return formats
