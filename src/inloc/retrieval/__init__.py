"""Step 1 of the pipeline: global descriptors (DenseVLAD or NetVLAD), a faiss index, recall@N.

``make_global_describer(cfg)`` hides which retriever is used: the returned object has ``describe(rgb)
-> (D,) float32 unit vector``, ``fit(images) -> self`` (no-op for NetVLAD), ``save(path)`` and the
classmethod ``load(path)``; ``fitted`` says whether ``fit`` is still needed.
"""
from __future__ import annotations

from pathlib import Path

from ..config import Config
from ..errors import InLocError
from .densevlad import DenseVLAD
from .index import GlobalIndex, pack_signs

__all__ = ["DenseVLAD", "GlobalIndex", "pack_signs", "make_global_describer", "load_global_describer"]


def make_global_describer(cfg: Config, model=None):
    """A fresh describer of ``cfg.retrieval.method`` ("densevlad" | "netvlad"). ``model``: an already
    loaded ``NetVLADModel`` to share (the dense features' network: the weights are loaded once)."""
    r = cfg.retrieval
    if r.method == "densevlad":
        return DenseVLAD(r.densevlad)
    if r.method == "netvlad":
        from .netvlad import NetVLADDescriber

        return NetVLADDescriber(r.netvlad_weights, r.netvlad_format, cfg.image.max_side,
                                r.netvlad_channels_last, model=model)
    raise InLocError(f"unknown retrieval method {r.method!r} (densevlad | netvlad)")


def load_global_describer(cfg: Config, path: str | Path):
    """Reload a describer saved by ``describer.save(path)`` (type from ``cfg.retrieval.method``)."""
    if cfg.retrieval.method == "netvlad":
        from .netvlad import NetVLADDescriber

        return NetVLADDescriber.load(path)
    if cfg.retrieval.method == "densevlad":
        return DenseVLAD.load(path)
    raise InLocError(f"unknown retrieval method {cfg.retrieval.method!r} (densevlad | netvlad)")
