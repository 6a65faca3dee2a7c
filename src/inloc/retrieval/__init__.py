"""Step 1 of the pipeline: global descriptors (DenseVLAD or NetVLAD), a faiss index, recall@N.

``make_global_describer(cfg)`` hides which retriever is used: the returned object is a ``GlobalDescriber``
(the protocol below), which is all the build and the Localizer know of it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, Sequence, runtime_checkable

import numpy as np

from ..config import Config
from ..errors import InLocError
from .densevlad import DenseVLAD
from .index import GlobalIndex, pack_signs

__all__ = [
    "DenseVLAD",
    "GlobalDescriber",
    "GlobalIndex",
    "pack_signs",
    "make_global_describer",
    "load_global_describer",
    "open_global_describer",
]


@runtime_checkable
class GlobalDescriber(Protocol):
    """A global image descriptor as the build sees it, in its order of use:

    1. ``learn(images)`` on ``learn_images`` (at most) evenly spread database images, then ``save``: what is
       learned before any descriptor exists (DenseVLAD: its vocabulary; NetVLAD: nothing, ``learn_images`` 0,
       and nothing is saved or loaded);
    2. ``describe_raw(rgb)`` per database image (stored in the feature shards);
    3. ``learn_whitening(raws)`` on all of them: True when it learned something to ``save`` (DenseVLAD's
       PCA-whitening), and ``whiten(raws)``: the final descriptors the index holds (identity for NetVLAD).

    A query's descriptor is ``describe(rgb)`` = ``whiten(describe_raw(rgb))``. ``load(path)`` (a classmethod)
    reads back what ``save`` wrote."""

    @property
    def learn_images(self) -> int: ...

    def learn(self, images: Sequence[np.ndarray]) -> None: ...

    def describe_raw(self, rgb: np.ndarray) -> np.ndarray: ...

    def learn_whitening(self, raws: np.ndarray) -> bool: ...

    def whiten(self, raws: np.ndarray) -> np.ndarray: ...

    def describe(self, rgb: np.ndarray) -> np.ndarray: ...

    def save(self, path: str | Path) -> None: ...


def make_global_describer(cfg: Config, model=None):
    """A fresh describer of ``cfg.retrieval.method`` ("densevlad" | "netvlad"). ``model``: an already
    loaded ``NetVLADModel`` to share (the dense features' network: the weights are loaded once)."""
    r = cfg.retrieval
    if r.method == "densevlad":
        return DenseVLAD(r.densevlad)
    if r.method == "netvlad":
        from .netvlad import NetVLADDescriber  # optional: torch

        return NetVLADDescriber(
            r.netvlad_weights, r.netvlad_format, cfg.image.max_side, r.netvlad_channels_last, model=model
        )
    raise InLocError(f"unknown retrieval method {r.method!r} (densevlad | netvlad)")


def load_global_describer(cfg: Config, path: str | Path):
    """Reload a describer saved by ``describer.save(path)`` (type from ``cfg.retrieval.method``)."""
    if cfg.retrieval.method == "netvlad":
        from .netvlad import NetVLADDescriber  # optional: torch

        return NetVLADDescriber.load(path)
    if cfg.retrieval.method == "densevlad":
        return DenseVLAD.load(path)
    raise InLocError(f"unknown retrieval method {cfg.retrieval.method!r} (densevlad | netvlad)")


def open_global_describer(cfg: Config, path: str | Path, model=None) -> GlobalDescriber:
    """The describer of a built store: ``cfg``'s, with what its build learned (``path``) when it learns
    anything (``learn_images`` > 0). ``model``: as for ``make_global_describer``."""
    d = make_global_describer(cfg, model)
    return type(d).load(path) if d.learn_images else d
