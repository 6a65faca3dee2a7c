"""NetVLAD global descriptor (paper sec. 4.1) behind the common describer interface.

Images larger than ``max_side`` are downscaled (antialiased) first, as the authors' code does with
1600 px; the network itself is ``inloc.features.vgg16``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..datasets.imageio import write_text
from ..errors import InLocError
from ..features.vgg16 import NetVLADModel, load_netvlad
from .densevlad import resize_max_side


class NetVLADDescriber:
    """``describe(rgb) -> (4096,)`` unit vector (K*D without whitening); ``fit`` is a no-op."""

    fitted = True

    def __init__(
        self,
        weights: str | Path | None = None,
        fmt: str = "auto",
        max_side: int = 1600,
        channels_last: bool = False,
        model: NetVLADModel | None = None,
    ) -> None:
        self.model = model or load_netvlad(weights, fmt, channels_last=channels_last)  # type: ignore[arg-type]
        self.max_side = int(max_side)

    @property
    def dim(self) -> int:
        return self.model.dim

    def fit(self, images=None) -> "NetVLADDescriber":
        return self

    # the build's steps (``GlobalDescriber``): nothing is learned, raw = final descriptor
    learn_images = 0

    def learn(self, images=None) -> None:
        """Nothing to learn (the network is trained)."""

    def learn_whitening(self, raws: np.ndarray) -> bool:
        return False

    def whiten(self, raws: np.ndarray) -> np.ndarray:
        """Identity: NetVLAD's descriptors are final."""
        return raws

    def describe_raw(self, rgb: np.ndarray) -> np.ndarray:
        return self.describe(rgb)

    def describe(self, rgb: np.ndarray) -> np.ndarray:
        return self.model.describe(resize_max_side(np.asarray(rgb), self.max_side)).astype(np.float32)

    def save(self, path: str | Path) -> None:
        """Record which weights were used (the weights themselves are not copied)."""
        m = self.model
        write_text(
            path,
            json.dumps(
                {
                    "format": "inloc.netvlad/1",
                    "weights": m.source,
                    "fmt": m.fmt,
                    "max_side": self.max_side,
                    "channels_last": m.channels_last,
                }
            )
            + "\n",
        )

    @classmethod
    def load(cls, path: str | Path) -> "NetVLADDescriber":
        p = Path(path)
        if not p.is_file():
            raise InLocError("NetVLAD describer file not found", p)
        try:
            d = json.loads(p.read_text())
            if d.get("format") != "inloc.netvlad/1":
                raise KeyError("format")
        except (json.JSONDecodeError, KeyError, AttributeError):
            raise InLocError("not a NetVLAD describer file", p) from None
        if d.get("bf16"):  # written with retrieval.netvlad_bf16, removed in issue 25
            raise InLocError("this NetVLAD describer used bf16, which was removed; rebuild the database", p)
        return cls(d["weights"], d["fmt"], d["max_side"], d["channels_last"])
