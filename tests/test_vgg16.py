"""VGG16-NetVLAD: both published weight layouts load and match an independent reference computation."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io
import torch
import torch.nn.functional as F

from inloc.errors import InLocError
from inloc.features.vgg16 import IMAGENET_MEAN, IMAGENET_STD, load_netvlad, random_weights

SMALL = dict(width_div=8, clusters=8)  # widths 8..64, D = 64, K = 8: fast, same code paths
IMG = (np.add.outer(np.arange(64), np.arange(96))[:, :, None] * np.array([1, 2, 3]) % 256).astype(np.uint8)
IMG = (IMG.astype(int) + np.random.default_rng(0).integers(0, 40, IMG.shape)).clip(0, 255).astype(np.uint8)


def _file_arrays(fmt: str, path):
    """Read the weights straight from the file, without the loader: convs (out,in,kh,kw), assign (K,D),
    stored centroids (as in the file), whitening (out,in) or None, preprocessing."""
    if fmt == "matlab":
        net = scipy.io.loadmat(str(path), struct_as_record=False, squeeze_me=True)["net"]
        L = list(net.layers)
        convs = [(np.transpose(l.weights[0], (3, 2, 0, 1)), l.weights[1]) for l in L[:29] if l.type == "conv"]
        vl = [l for l in L if l.name == "vlad:core"][0]
        wp = [l for l in L if l.name == "WPCA"]
        W = (np.squeeze(wp[0].weights[0]).T, wp[0].weights[1]) if wp else None
        mean = np.asarray(net.meta.normalization.averageImage).reshape(-1, 3).mean(0)
        return convs, vl.weights[0].T, vl.weights[1].T, W, (mean, np.ones(3), 1.0)
    ck = torch.load(str(path), weights_only=True)["state_dict"]
    idx = sorted({int(k.split(".")[1]) for k in ck if k.startswith("encoder.")})
    convs = [(ck[f"encoder.{i}.weight"].numpy(), ck[f"encoder.{i}.bias"].numpy()) for i in idx]
    K = ck["pool.centroids"].shape[0]
    W = None
    if "WPCA.0.weight" in ck:
        W = (ck["WPCA.0.weight"].numpy()[:, :, 0, 0], ck["WPCA.0.bias"].numpy())
    return (
        convs,
        ck["pool.conv.weight"].numpy().reshape(K, -1),
        ck["pool.centroids"].numpy(),
        W,
        (np.array(IMAGENET_MEAN), np.array(IMAGENET_STD), 1 / 255),
    )


def _reference(fmt, path, img, centroid_sign=None, flatten=None):
    """Direct re-implementation: VGG16 by F.conv2d, NetVLAD by an explicit loop over clusters (numpy)."""
    convs, assign, cents, W, (mean, std, scale) = _file_arrays(fmt, path)
    centroids = -cents if (centroid_sign or ("neg" if fmt == "matlab" else "pos")) == "neg" else cents
    flatten = flatten or ("D" if fmt == "matlab" else "K")
    x = torch.tensor(((img * scale - mean) / std).transpose(2, 0, 1)[None], dtype=torch.float64)
    pools_after = {1, 3, 6, 9}  # VGG16: pool after conv1_2, conv2_2, conv3_3, conv4_3
    conv3 = None
    for i, (w, b) in enumerate(convs):
        x = F.conv2d(x, torch.tensor(w, dtype=torch.float64), torch.tensor(b, dtype=torch.float64), padding=1)
        if i < 12:
            x = F.relu(x)
        if i in pools_after:
            x = F.max_pool2d(x, 2)
            if i == 6:
                conv3 = x[0].numpy()
    f = x[0].numpy()
    f = f / np.linalg.norm(f, axis=0, keepdims=True)
    D = f.shape[0]
    X = f.reshape(D, -1).T  # (N, D)
    s = X @ assign.T
    a = np.exp(s - s.max(1, keepdims=True))
    a /= a.sum(1, keepdims=True)
    V = np.zeros((len(centroids), D))
    for k in range(len(centroids)):
        V[k] = (a[:, k : k + 1] * (X - centroids[k])).sum(0)
        V[k] /= np.linalg.norm(V[k])
    v = (V.T if flatten == "D" else V).ravel()
    v /= np.linalg.norm(v)
    if W is not None:
        v = W[0] @ v + W[1]
        v /= np.linalg.norm(v)
    return {"conv3": conv3 / np.linalg.norm(conv3, axis=0, keepdims=True), "conv5": f, "global": v}


@pytest.mark.parametrize("fmt,whiten", [("matlab", 32), ("pytorch", None), ("pytorch", 48)])
def test_loader_matches_reference(tmp_path, fmt, whiten):
    path = random_weights(
        fmt, tmp_path / ("w.mat" if fmt == "matlab" else "w.pth.tar"), seed=3, whiten_dim=whiten, **SMALL
    )
    torch.load(str(path), weights_only=True) if fmt == "pytorch" else None  # loadable safely
    model = load_netvlad(path)  # fmt from the extension
    assert model.fmt == fmt
    out = model.forward_all(IMG)
    ref = _reference(fmt, path, IMG)
    assert out["conv3"].shape == (32, 8, 12) and out["conv5"].shape == (64, 4, 6)
    assert out["global"].shape == ((whiten or 8 * 64),)
    assert out["global"].dtype == np.float32
    assert np.linalg.norm(out["global"]) == pytest.approx(1, abs=1e-5)
    np.testing.assert_allclose(np.linalg.norm(out["conv5"], axis=0), 1, atol=1e-5)
    for k in ("conv3", "conv5", "global"):
        np.testing.assert_allclose(out[k], ref[k], atol=2e-4, err_msg=k)
    np.testing.assert_array_equal(model.forward_all(IMG)["global"], out["global"])  # deterministic


def test_matlab_centroid_sign_and_d_major_flattening(tmp_path):
    path = random_weights("matlab", tmp_path / "id.mat", seed=5, identity_whitening=True, **SMALL)
    g = load_netvlad(path, "matlab").forward_all(IMG)["global"]
    np.testing.assert_allclose(g, _reference("matlab", path, IMG)["global"], atol=2e-4)
    # identity WPCA: the output IS the VLAD vector, so the order and the sign are observable
    wrong_order = _reference("matlab", path, IMG, flatten="K")["global"]
    wrong_sign = _reference("matlab", path, IMG, centroid_sign="pos")["global"]
    assert np.abs(g - wrong_order).max() > 1e-2
    assert np.abs(g - wrong_sign).max() > 1e-2


def test_pytorch_k_major_flattening(tmp_path):
    path = random_weights("pytorch", tmp_path / "k.pth.tar", seed=6, whiten_dim=None, **SMALL)
    g = load_netvlad(path).forward_all(IMG)["global"]
    assert np.abs(g - _reference("pytorch", path, IMG, flatten="D")["global"]).max() > 1e-2
    np.testing.assert_allclose(g, _reference("pytorch", path, IMG)["global"], atol=2e-4)


def test_channels_last_close_to_default_layout(tmp_path):
    path = random_weights("matlab", tmp_path / "w.mat", seed=3, whiten_dim=32, **SMALL)
    g = load_netvlad(path).forward_all(IMG)["global"]
    gc = load_netvlad(path, channels_last=True).forward_all(IMG)["global"]
    np.testing.assert_allclose(gc, g, atol=1e-5)  # the same network: only the sums' order may differ


def test_missing_weights_say_where(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    with pytest.raises(InLocError, match="checkpoints"):
        load_netvlad(None)
    with pytest.raises(InLocError, match="not found"):
        load_netvlad(tmp_path / "nope.mat")
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    random_weights("matlab", tmp_path / "hub" / "checkpoints" / "Pitts30K_struct.mat", **SMALL, whiten_dim=16)
    assert load_netvlad(None).dim == 16


def test_bad_files_raise(tmp_path):
    bad = tmp_path / "bad.mat"
    bad.write_bytes(b"not a mat file")
    with pytest.raises(InLocError, match="bad.mat"):
        load_netvlad(bad)
    ck = tmp_path / "bad.pth"
    torch.save({"state_dict": {"x": torch.zeros(1)}}, str(ck))
    with pytest.raises(InLocError, match="pool.conv.weight"):
        load_netvlad(ck)
    with pytest.raises(InLocError, match="format"):
        load_netvlad(ck, fmt="onnx")  # type: ignore[arg-type]
