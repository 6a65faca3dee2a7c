"""``Config``: every section of the configuration in one validated, JSON-serialisable object."""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field, is_dataclass
from pathlib import Path
from typing import Any, Callable

from .. import configcheck
from ..configcheck import PosInt
from ..errors import InLocError
from .baselines import BaselineConfig
from .pipeline import (
    AcceptanceConfig,
    DenseFeatureConfig,
    EvalConfig,
    HomographyConfig,
    ImageConfig,
    MatchingConfig,
    PnPConfig,
    PVConfig,
    QueryCameraConfig,
    RetrievalConfig,
)
from .serve import ServeConfig

# Options removed in issue 25 (benchmarks/RESULTS.md "Options removed in issue 25"): a config file written
# before (a database's config.json, a run's .config.json) still loads when it holds the behaviour that was
# kept; any other value is an error naming the removal.
REMOVED: dict[str, tuple[Callable[[Any], bool], str]] = {
    "matching.fine_gemm": (lambda v: v == "numpy", "the fine products always use numpy's BLAS"),
    "matching.compact_windows": (lambda v: v is True, "fine windows are always compacted"),
    "matching.chunk": (
        lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 16,
        "matching.compact_batch bounds the fine batches",
    ),
    "matching.fine_subsample": (lambda v: v == 1, "the fine level is always matched at full resolution"),
    "pv.shared_query_grid": (lambda v: v is False, "the query is always described per candidate mask"),
    "pv.contrast_measure": (lambda v: v == "mass", "DensePV's contrast is always VLFeat's (\"mass\")"),
    "retrieval.netvlad_bf16": (lambda v: v is False, "NetVLAD always runs in float32"),
    "matching.coarse_batch": (lambda v: v == 1, "each shortlisted image's coarse product is its own"),
    "matching.coarse_gemm": (lambda v: v == "numpy", "the coarse products always use numpy's BLAS"),
    "homography.prune": (lambda v: v is False, "every shortlisted image of a stage is verified"),
    "homography.early_skip_pv": (lambda v: v is True, "a head stage that cannot stop early skips DensePV"),
}


def _drop_removed(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` without the keys of ``REMOVED`` (``d`` itself is never modified); a removed option set to
    anything but the behaviour that was kept raises InLocError."""
    out = d
    for key, (kept, why) in REMOVED.items():
        *parents, leaf = key.split(".")
        node: Any = out
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
        if not isinstance(node, dict) or leaf not in node:
            continue
        if not kept(node[leaf]):
            raise InLocError(f"config {key} = {node[leaf]!r}: this option was removed ({why})")
        if out is d:  # first removed key: drop it (and the later ones) from a copy
            out = copy.deepcopy(d)
            node = out
            for part in parents:
                node = node[part]
        del node[leaf]
    return out


@dataclass
class Config:
    name: str = "default"  # preset name (logs and reports)
    image: ImageConfig = field(default_factory=ImageConfig)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    dense: DenseFeatureConfig = field(default_factory=DenseFeatureConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    homography: HomographyConfig = field(default_factory=HomographyConfig)
    pnp: PnPConfig = field(default_factory=PnPConfig)
    pv: PVConfig = field(default_factory=PVConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    baselines: BaselineConfig = field(default_factory=BaselineConfig)  # issue 8
    query_camera: QueryCameraConfig = field(default_factory=QueryCameraConfig)
    serve: ServeConfig = field(default_factory=ServeConfig)  # issue 15
    num_threads: PosInt = 2  # threads the Localizer runs its stages on (results do not depend on it)
    pin_library_threads: bool = True  # a Localizer pins BLAS / torch / faiss / OpenCV pools to one thread

    def __post_init__(self) -> None:
        configcheck.check(self)  # every field against its type hint (``inloc.configcheck``)

    # ---------------------------------------------------------------------------------- I/O
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Config":
        """A validated Config; missing keys take their defaults, unknown keys and bad values raise InLocError
        (keys of ``REMOVED`` holding the kept behaviour are dropped)."""
        if not isinstance(d, dict):
            raise InLocError(f"a config must be a JSON object, got {type(d).__name__}")
        return configcheck.from_dict(cls, _drop_removed(d))

    def save(self, path: str | Path) -> None:
        from ..datasets.imageio import write_text

        write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "Config":
        p = Path(path)
        if not p.is_file():
            raise InLocError("config file not found", p)
        try:
            return cls.from_dict(json.loads(p.read_text()))
        except json.JSONDecodeError as e:
            raise InLocError(f"invalid config JSON ({e})", p) from None
        except InLocError as e:
            raise InLocError(str(e), p) from None

    def replace(self, **overrides: Any) -> "Config":
        """A validated copy with dotted overrides, e.g. ``cfg.replace(**{"retrieval.top_k": 50})``; a section
        may be replaced whole (a dict or a config dataclass). ``self`` is never modified."""
        d = self.to_dict()
        for key, value in overrides.items():
            configcheck.hint_of(Config, key)  # unknown keys: "did you mean"
            node = d
            *parents, leaf = key.split(".")
            for p in parents:
                node = node[p]
            node[leaf] = dataclasses.asdict(value) if is_dataclass(value) and not isinstance(value, type) else value
        return Config.from_dict(d)

    def replace_text(self, overrides: dict[str, str]) -> "Config":
        """``replace`` with command-line strings (``--set key=value``), each parsed to its field's type:
        int, float (``inf``), bool (true/false), ``none``, tuples (``4,6,8`` or ``[4,6,8]``), choices."""
        return self.replace(
            **{k: configcheck.parse_text(v, configcheck.hint_of(Config, k), k) for k, v in overrides.items()}
        )
