"""VGG16 + NetVLAD in plain torch (no torchvision), with loaders for both published weight formats.

One forward pass yields the three things InLoc uses (see ../shared/reference/inloc-parameters.md):
  * ``conv3``  = ReLU(pool3(conv3_3)) (torchvision ``features[:17]``), stride 8, L2 per location;
  * ``conv5``  = conv5_3 before ReLU (``features[:29]``), stride 16, L2 per location;
  * ``global`` = NetVLAD(conv5) (soft assignment, intra-normalisation, L2), then PCA-whitening + L2 when
    the weights carry it (MATLAB Pitts30k model: 32768 -> 4096).

Weight formats:
  * ``matlab``  - the MatConvNet model converted to plain structs (``Pitts30K_struct.mat``): ``net.layers``
    0-28 VGG convs (kh, kw, in, out), layer "vlad:core" (30) = assignment weights D x K and NEGATED
    centroids D x K, layer "WPCA" (33) = 1 x 1 x 32768 x 4096 + bias; VLAD flattened D-major; input RGB
    0-255 minus ``net.meta.normalization.averageImage``.
  * ``pytorch`` - a pytorch-NetVlad checkpoint: ``state_dict`` keys ``encoder.{i}.*``, ``pool.conv.weight``
    (K x D x 1 x 1, optional bias), ``pool.centroids`` (K x D), optional ``WPCA.0.{weight,bias}``;
    VLAD flattened K-major; input RGB/255 with ImageNet mean/std.
Channel widths and K are read from the file, so reduced random models (tests) load through the same code.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InLocError
from ..threads import pin_this_thread

pin_this_thread()  # imported into a pinned process: torch's threads pinned too (see inloc.threads)

VGG16_WIDTHS = (64, 128, 256, 512, 512)
VGG16_BLOCKS = (2, 2, 3, 3, 3)  # convs per block
CONV3_INDEX = 17  # features[:17] ends with pool3 (after relu3_3)
CONV5_INDEX = 29  # features[:29] ends with conv5_3 (before its ReLU)
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # pytorch-NetVlad preprocessing (torchvision VGG16)
IMAGENET_STD = (0.229, 0.224, 0.225)
# File names looked for in the torch hub cache when no path is given, in this order.
KNOWN_FILES = (
    "Pitts30K_struct.mat",
    "vd16_pitts30k_conv5_3_vlad_preL2_intra_white.mat",
    "netvlad_pitts30k.pth.tar",
    "pytorch-netvlad_vgg16_pitts30k.pth.tar",
    "checkpoint.pth.tar",
)

Format = Literal["auto", "matlab", "pytorch"]


def _vgg_layers(widths: tuple[int, ...]) -> list[nn.Module]:
    """torchvision ``vgg16.features`` layout up to conv5_3 (indices 0..28, same numbering)."""
    layers: list[nn.Module] = []
    cin = 3
    for b, (w, n) in enumerate(zip(widths, VGG16_BLOCKS)):
        for i in range(n):
            layers.append(nn.Conv2d(cin, w, 3, padding=1))
            cin = w
            if not (b == len(widths) - 1 and i == n - 1):  # conv5_3 is the last layer: no ReLU
                layers.append(nn.ReLU(inplace=False))
        if b < len(widths) - 1:
            layers.append(nn.MaxPool2d(2, 2))
    return layers


def l2n(x: torch.Tensor, dim: int) -> torch.Tensor:
    return F.normalize(x, p=2, dim=dim, eps=1e-12)


class NetVLAD(nn.Module):
    """NetVLAD pooling: soft assignment (1x1 conv), residual aggregation, intra-norm, flatten, L2."""

    def __init__(
        self, clusters: int, dim: int, flatten: Literal["D-major", "K-major"], assign_bias: bool = False
    ) -> None:
        super().__init__()
        self.assign = nn.Linear(dim, clusters, bias=assign_bias)
        self.centroids = nn.Parameter(torch.zeros(clusters, dim))  # true centroids (not negated)
        self.flatten = flatten

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, D, H, W) L2-normalised local descriptors -> (B, K*D) unit vectors."""
        B, D = x.shape[:2]
        xf = x.reshape(B, D, -1)  # (B, D, N)
        a = torch.softmax(self.assign(xf.transpose(1, 2)), dim=2)  # (B, N, K)
        vlad = a.transpose(1, 2) @ xf.transpose(1, 2)  # (B, K, D): sum_n a_kn x_n
        vlad = vlad - a.sum(1)[:, :, None] * self.centroids[None]  # - (sum_n a_kn) c_k
        vlad = l2n(vlad, dim=2)  # intra-normalisation
        if self.flatten == "D-major":
            vlad = vlad.transpose(1, 2)
        return l2n(vlad.reshape(B, -1), dim=1)


class VGG16NetVLAD(nn.Module):
    """VGG16 (to conv5_3) + NetVLAD + optional PCA-whitening. ``forward`` returns conv3, conv5, global."""

    def __init__(
        self,
        widths: tuple[int, ...] = VGG16_WIDTHS,
        clusters: int = 64,
        flatten: Literal["D-major", "K-major"] = "D-major",
        whiten_dim: int | None = 4096,
        assign_bias: bool = False,
    ) -> None:
        super().__init__()
        self.features = nn.Sequential(*_vgg_layers(tuple(widths)))
        d = widths[-1]
        self.pool = NetVLAD(clusters, d, flatten, assign_bias)
        self.whiten = nn.Linear(clusters * d, whiten_dim) if whiten_dim else None

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        conv3 = self.features[:CONV3_INDEX](x)
        conv5 = l2n(self.features[CONV3_INDEX:CONV5_INDEX](conv3), dim=1)
        g = self.pool(conv5)
        if self.whiten is not None:
            g = l2n(self.whiten(g), dim=1)
        return {"conv3": l2n(conv3, dim=1), "conv5": conv5, "global": g}


@dataclass
class NetVLADModel:
    """A loaded network plus the preprocessing of its weight format."""

    net: VGG16NetVLAD
    fmt: str
    mean: np.ndarray  # (3,) subtracted from the input (on the format's scale)
    std: np.ndarray  # (3,)
    scale: float  # input = rgb_uint8 * scale
    channels_last: bool = False  # channels_last memory format (CPU speed only)
    source: str = ""

    def __post_init__(self) -> None:
        self.net.eval()
        if self.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)

    @property
    def dim(self) -> int:
        return self.net.whiten.out_features if self.net.whiten is not None else self.net.pool.centroids.numel()

    def preprocess(self, rgb: np.ndarray) -> torch.Tensor:
        a = np.asarray(rgb)
        if a.ndim != 3 or a.shape[2] != 3:
            raise InLocError(f"NetVLAD expects an HxWx3 RGB image, got shape {a.shape}")
        x = (a.astype(np.float32) * self.scale - self.mean) / self.std
        t = torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]
        return t.contiguous(memory_format=torch.channels_last) if self.channels_last else t

    @torch.inference_mode()
    def forward_all(self, rgb: np.ndarray) -> dict[str, np.ndarray]:
        """HxWx3 uint8 RGB -> conv3 (C,H/8,W/8), conv5 (D,H/16,W/16), global (dim,): float32 numpy."""
        out = self.net(self.preprocess(rgb))
        return {k: v[0].float().contiguous().numpy() for k, v in out.items()}

    def describe(self, rgb: np.ndarray) -> np.ndarray:
        return self.forward_all(rgb)["global"]


# ------------------------------------------------------------------------------------------ loaders
def _hub_dir() -> Path:
    return Path(torch.hub.get_dir()) / "checkpoints"


def _find_weights() -> Path:
    d = _hub_dir()
    for name in KNOWN_FILES:
        if (d / name).is_file():
            return d / name
    raise InLocError(
        "no NetVLAD weights found. Put the MATLAB struct model (Pitts30K_struct.mat) or a "
        "pytorch-NetVlad checkpoint (.pth.tar) there, named one of "
        f"{list(KNOWN_FILES)}, or pass its path (config retrieval.netvlad_weights)",
        d,
    )


def _guess_format(path: Path) -> str:
    return "matlab" if path.suffix.lower() == ".mat" else "pytorch"


def load_netvlad(path: str | Path | None = None, fmt: Format = "auto", channels_last: bool = False) -> NetVLADModel:
    """Load NetVLAD weights (MATLAB struct .mat or pytorch-NetVlad checkpoint); None = torch hub cache."""
    p = Path(path) if path is not None else _find_weights()
    if not p.is_file():
        raise InLocError("NetVLAD weights file not found", p)
    if fmt == "auto":
        fmt = _guess_format(p)
    if fmt == "matlab":
        net, mean = _load_matlab(p)
        return NetVLADModel(net, "matlab", mean, np.ones(3, np.float32), 1.0, channels_last, str(p))
    if fmt == "pytorch":
        net = _load_pytorch(p)
        return NetVLADModel(
            net,
            "pytorch",
            np.array(IMAGENET_MEAN, np.float32),
            np.array(IMAGENET_STD, np.float32),
            1 / 255,
            channels_last,
            str(p),
        )
    raise InLocError(f"unknown NetVLAD weight format {fmt!r} (auto | matlab | pytorch)", p)


def _field(obj, name: str, path: Path):
    try:
        return getattr(obj, name)
    except AttributeError:
        raise InLocError(f"MATLAB NetVLAD model has no field {name!r}", path) from None


def _layer_weights(layer) -> list[np.ndarray]:
    w = getattr(layer, "weights", None)
    if w is None:
        return []
    if isinstance(w, np.ndarray) and w.dtype == object:
        return [np.asarray(v) for v in w.ravel()]
    return [np.asarray(w)] if np.size(w) else []


def _load_matlab(path: Path) -> tuple[VGG16NetVLAD, np.ndarray]:
    import scipy.io

    try:
        mat = scipy.io.loadmat(str(path), struct_as_record=False, squeeze_me=True)
    except Exception as e:  # scipy raises several types for bad/v7.3 files
        raise InLocError(f"cannot read MATLAB NetVLAD model ({e})", path) from None
    if "net" not in mat:
        raise InLocError("MATLAB NetVLAD model has no 'net' struct", path)
    net = mat["net"]
    layers = list(np.atleast_1d(_field(net, "layers", path)))
    names = [str(getattr(l, "name", "")) for l in layers]
    convs = [l for l in layers[:CONV5_INDEX] if len(_layer_weights(l)) == 2]
    if len(convs) != 13:
        raise InLocError(f"expected 13 VGG16 conv layers in net.layers[0:29], found {len(convs)}", path)
    vlad_i = names.index("vlad:core") if "vlad:core" in names else 30
    wpca_i = names.index("WPCA") if "WPCA" in names else 33
    if vlad_i >= len(layers) or len(_layer_weights(layers[vlad_i])) < 2:
        raise InLocError("no 'vlad:core' layer with (assignment, centroid) weights", path)
    assign, neg_centroids = _layer_weights(layers[vlad_i])[:2]  # D x K each
    wp = _layer_weights(layers[wpca_i]) if wpca_i < len(layers) else []
    widths = tuple(int(_layer_weights(convs[i])[0].shape[3]) for i in np.cumsum(VGG16_BLOCKS) - 1)
    D, K = assign.shape
    whiten_dim = int(np.asarray(wp[0]).squeeze().shape[1]) if wp else None
    model = VGG16NetVLAD(widths, K, "D-major", whiten_dim)
    sd: dict[str, torch.Tensor] = {}
    conv_modules = [i for i, m in enumerate(model.features) if isinstance(m, nn.Conv2d)]
    for i, layer in zip(conv_modules, convs):
        w, b = _layer_weights(layer)
        sd[f"features.{i}.weight"] = torch.from_numpy(
            np.ascontiguousarray(np.asarray(w, np.float32).transpose(3, 2, 0, 1))
        )  # (kh,kw,in,out) -> (out,in,kh,kw)
        sd[f"features.{i}.bias"] = torch.from_numpy(np.asarray(b, np.float32).reshape(-1))
    sd["pool.assign.weight"] = torch.from_numpy(np.ascontiguousarray(np.asarray(assign, np.float32).T))
    sd["pool.centroids"] = torch.from_numpy(np.ascontiguousarray(-np.asarray(neg_centroids, np.float32).T))
    if wp:
        W = np.asarray(wp[0], np.float32).squeeze()  # IN x OUT
        sd["whiten.weight"] = torch.from_numpy(np.ascontiguousarray(W.T))
        sd["whiten.bias"] = torch.from_numpy(np.asarray(wp[1], np.float32).reshape(-1))
    _load_state(model, sd, path)
    try:
        avg = np.asarray(net.meta.normalization.averageImage, np.float32)
    except AttributeError:
        raise InLocError("MATLAB NetVLAD model has no net.meta.normalization.averageImage", path) from None
    if avg.size % 3:
        raise InLocError(f"averageImage has shape {avg.shape}, expected (H,W,3) or (3,)", path)
    return model, avg.reshape(-1, 3).mean(0)


def _load_pytorch(path: Path) -> VGG16NetVLAD:
    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:
        raise InLocError(f"cannot read pytorch-NetVlad checkpoint ({e})", path) from None
    sd = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else None
    if not isinstance(sd, dict):
        raise InLocError("checkpoint holds no state_dict", path)
    sd = {k.removeprefix("module."): v for k, v in sd.items()}
    for key in ("pool.conv.weight", "pool.centroids"):
        if key not in sd:
            raise InLocError(f"checkpoint has no {key!r} (not a pytorch-NetVlad VGG16 model?)", path)
    convs = sorted(int(k.split(".")[1]) for k in sd if k.startswith("encoder.") and k.endswith(".weight"))
    if len(convs) != 13:
        raise InLocError(f"expected 13 encoder conv layers, found {len(convs)}", path)
    widths = tuple(int(sd[f"encoder.{convs[i]}.weight"].shape[0]) for i in np.cumsum(VGG16_BLOCKS) - 1)
    K, D = sd["pool.centroids"].shape
    has_bias = "pool.conv.bias" in sd
    whiten_dim = int(sd["WPCA.0.weight"].shape[0]) if "WPCA.0.weight" in sd else None
    model = VGG16NetVLAD(widths, int(K), "K-major", whiten_dim, has_bias)
    out = {f"features.{k.split('.', 1)[1]}": v for k, v in sd.items() if k.startswith("encoder.")}
    out["pool.assign.weight"] = sd["pool.conv.weight"].reshape(K, D)
    if has_bias:
        out["pool.assign.bias"] = sd["pool.conv.bias"].reshape(K)
    out["pool.centroids"] = sd["pool.centroids"]
    if whiten_dim:
        out["whiten.weight"] = sd["WPCA.0.weight"].reshape(whiten_dim, -1)
        out["whiten.bias"] = sd["WPCA.0.bias"].reshape(-1)
    _load_state(model, {k: v.float() for k, v in out.items()}, path)
    return model


def _load_state(model: nn.Module, sd: dict[str, torch.Tensor], path: Path) -> None:
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise InLocError(f"NetVLAD weights do not fit a VGG16-NetVLAD ({str(e).splitlines()[0]})", path) from None


# ------------------------------------------------------------------------------------------ tests
def random_weights(
    fmt: Literal["matlab", "pytorch"],
    path: str | Path,
    seed: int = 0,
    width_div: int = 1,
    clusters: int = 64,
    whiten_dim: int | None = 4096,
    identity_whitening: bool = False,
) -> Path:
    """Write random VGG16-NetVLAD weights in a published file layout (test helper).

    ``width_div`` divides the VGG channel widths (small test models); ``whiten_dim`` None = no WPCA
    (the pytorch-NetVlad default); ``identity_whitening`` writes an identity WPCA (K*D x K*D, zero bias)
    so the flattening order can be checked.
    """
    rng = np.random.default_rng(seed)
    widths = tuple(max(1, w // width_div) for w in VGG16_WIDTHS)
    D = widths[-1]
    convs = []  # (out, in, kh, kw) numpy, He-scaled so activations neither vanish nor explode
    cin = 3
    for w, n in zip(widths, VGG16_BLOCKS):
        for _ in range(n):
            convs.append(
                (
                    rng.normal(0, np.sqrt(2 / (9 * cin)), (w, cin, 3, 3)).astype(np.float32),
                    rng.normal(0, 0.01, w).astype(np.float32),
                )
            )
            cin = w
    centroids = rng.normal(0, 1, (clusters, D)).astype(np.float32)
    centroids /= np.linalg.norm(centroids, axis=1, keepdims=True)
    assign = (rng.normal(0, 1, (clusters, D)) * 5).astype(np.float32)
    if identity_whitening:
        whiten_dim = clusters * D
        Wp, bp = np.eye(whiten_dim, dtype=np.float32), np.zeros(whiten_dim, np.float32)
    elif whiten_dim:
        Wp = (rng.normal(0, 1, (whiten_dim, clusters * D)) / np.sqrt(clusters * D)).astype(np.float32)
        bp = rng.normal(0, 0.01, whiten_dim).astype(np.float32)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "matlab":
        import scipy.io

        layers = []
        names = [f"conv{b + 1}_{i + 1}" for b, n in enumerate(VGG16_BLOCKS) for i in range(n)]
        it = iter(zip(names, convs))
        for m in _vgg_layers(widths):
            if isinstance(m, nn.Conv2d):
                name, (w, b) = next(it)
                layers.append(_mat_layer(name, "conv", [w.transpose(2, 3, 1, 0), b]))  # -> (kh,kw,in,out)
            else:
                layers.append(
                    _mat_layer(
                        "relu" if isinstance(m, nn.ReLU) else "pool", "relu" if isinstance(m, nn.ReLU) else "pool", []
                    )
                )
        layers.append(_mat_layer("preL2", "normalize", []))
        layers.append(_mat_layer("vlad:core", "custom", [assign.T.copy(), -centroids.T.copy()]))  # D x K
        layers.append(_mat_layer("vlad:intranorm", "custom", []))
        layers.append(_mat_layer("vlad:L2", "custom", []))
        if whiten_dim:
            layers.append(_mat_layer("WPCA", "conv", [Wp.T.reshape(1, 1, *Wp.T.shape), bp]))
            layers.append(_mat_layer("finalL2", "custom", []))
        avg = np.broadcast_to(rng.uniform(100, 140, 3).astype(np.float32), (4, 4, 3)).copy()
        lay = np.empty(len(layers), dtype=object)
        lay[:] = layers
        net = {"layers": lay, "meta": {"normalization": {"averageImage": avg}}}
        scipy.io.savemat(str(path), {"net": net}, appendmat=False)
    elif fmt == "pytorch":
        sd: dict[str, torch.Tensor] = {}
        it = iter(convs)
        for i, m in enumerate(_vgg_layers(widths)):
            if isinstance(m, nn.Conv2d):
                w, b = next(it)
                sd[f"encoder.{i}.weight"], sd[f"encoder.{i}.bias"] = torch.from_numpy(w), torch.from_numpy(b)
        sd["pool.conv.weight"] = torch.from_numpy(assign[:, :, None, None].copy())
        sd["pool.centroids"] = torch.from_numpy(centroids)
        if whiten_dim:
            sd["WPCA.0.weight"] = torch.from_numpy(Wp[:, :, None, None].copy())
            sd["WPCA.0.bias"] = torch.from_numpy(bp)
        torch.save({"epoch": 1, "best_score": 0.0, "state_dict": sd}, str(path))
    else:
        raise InLocError(f"unknown NetVLAD weight format {fmt!r}")
    return path


def _mat_layer(name: str, kind: str, weights: list[np.ndarray]) -> dict:
    w = np.empty(len(weights), dtype=object)
    w[:] = weights
    return {"name": name, "type": kind, "weights": w}
