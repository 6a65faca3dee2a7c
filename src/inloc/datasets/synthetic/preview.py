"""A contact sheet of a generated building: a few cutouts (top rows) and queries (bottom rows)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ...errors import InLocError
from ..imageio import read_rgb


def contact_sheet(
    root: str | Path, n_cutouts: int = 8, n_queries: int = 8, thumb_w: int = 240, cols: int = 4
) -> np.ndarray:
    """HxWx3 uint8 mosaic: evenly spaced pitch-0 cutouts, then the first queries (labelled)."""
    root = Path(root)
    cuts = sorted((root / "database/cutouts").glob("*/*/*_0.jpg"))
    qs = sorted((root / "query/iphone7").glob("*.jpg"))
    if not cuts:
        raise InLocError("no cutouts to show", root)
    pick = [cuts[i] for i in np.linspace(0, len(cuts) - 1, min(n_cutouts, len(cuts))).astype(int)]
    pick += qs[:n_queries]
    th = thumb_w * 3 // 4
    tiles = []
    for p in pick:
        im = cv2.resize(read_rgb(p), (thumb_w, th), interpolation=cv2.INTER_AREA)
        label = (
            ("db " + "/".join(p.relative_to(root / "database/cutouts").parts[:2]))
            if "cutouts" in str(p)
            else "query " + p.stem
        )
        cv2.putText(im, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
        tiles.append(im)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i : i + cols], axis=1) for i in range(0, len(tiles), cols)]
    return np.concatenate(rows, axis=0)
