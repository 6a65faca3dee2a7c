"""Images the service's web page shows for a result: previews, the DensePV rendering at the estimated pose
and the camera on a top-down map of its floor. Pure functions of the Localizer's data and a result; the
service runs them on its worker thread (the Localizer is not thread-safe)."""

from __future__ import annotations

import io
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..errors import InLocError
from ..geometry import Pose

if TYPE_CHECKING:
    from ..localizer import Localizer
    from ..results import LocalizationResult


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise InLocError("cannot encode JPEG")
    return buf.tobytes()


def preview(rgb: np.ndarray, long_side: int) -> np.ndarray:
    """``rgb`` shrunk (never enlarged) to ``long_side`` pixels on its longer side."""
    h, w = rgb.shape[:2]
    s = min(1.0, long_side / max(h, w))
    if s == 1.0:
        return rgb
    return cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def database_image(loc: "Localizer", res: "LocalizationResult") -> np.ndarray:
    """The best database image of a result (looked up by the name the localizer returned)."""
    if res.db_name is None:
        raise KeyError("this result has no database image")
    return loc.dataset.db_by_name()[res.db_name].load_image()


def rendering(loc: "Localizer", res: "LocalizationResult") -> np.ndarray:
    """DensePV's view: the candidate's points rendered from the estimated pose at the render scale."""
    from ..verify.render import render_camera, render_points

    if res.pose is None or res.db_name is None or res.camera is None:
        raise KeyError("this result has no pose to render")
    d = loc.dataset.db_by_name()[res.db_name]
    xyz, rgb = loc.points_for(d, res.pose)
    return render_points(xyz, rgb, res.pose, render_camera(res.camera, loc.config.pv), loc.config.pv.splat).rgb


def plan_axes(poses: list[Pose]) -> np.ndarray:
    """2x3 rows spanning the floor plane: orthogonal to gravity, estimated as the mean camera 'down'
    (camera +y in the world) of the database views, which are taken upright."""
    down = np.mean([p.R.T @ np.array([0.0, 1.0, 0.0]) for p in poses], axis=0)
    up = -down / max(np.linalg.norm(down), 1e-12)
    e1 = np.eye(3)[int(np.argmin(np.abs(up)))]
    e1 = e1 - up * (e1 @ up)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1)])


def floor_map(
    loc: "Localizer", floor: str, pose: Pose | None, label: str, n_points: int, height_band_m: float = 1.0
) -> bytes:
    """PNG: the floor's scan points within ``height_band_m`` of the database cameras' height seen from
    above, the database camera centres, and ``pose``'s camera with its viewing direction."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    db = [d for d in loc.db if d.floor == floor]
    if not db:
        raise KeyError(f"unknown floor {floor!r}")
    A = plan_axes([d.pose for d in db])
    scans = list(dict.fromkeys(d.scan for d in db if d.scan))
    per = max(1, n_points // max(1, len(scans)))
    xyz, rgb = [], []
    for s in scans:  # stored points are pre-shuffled: a prefix is a uniform sample
        pts = loc.store.read_points(s) if loc.config.pv.enabled else None
        if pts is None and s in loc.dataset.scans:
            pts = loc.dataset.scans[s].load()
            idx = np.random.default_rng(0).permutation(len(pts[0]))[:per]
            pts = (pts[0][idx], pts[1][idx])
        if pts is not None:
            xyz.append(np.asarray(pts[0][:per], float))
            rgb.append(np.asarray(pts[1][:per]))
    C = np.array([d.pose.center for d in db]) @ A.T
    P = np.zeros((0, 2))
    if xyz:
        X, col = np.concatenate(xyz), np.concatenate(rgb)
        up = np.cross(A[0], A[1])
        h_cam = float(np.median([d.pose.center @ up for d in db]))
        keep = np.abs(X @ up - h_cam) <= height_band_m  # walls and furniture, not floor and ceiling
        P, col = X[keep] @ A.T, col[keep]
    span = np.ptp(np.concatenate([P, C]), axis=0) + 1.0
    aspect = float(np.clip(span[1] / span[0], 0.4, 2.5))
    fig = Figure(figsize=(7, 1.0 + 6 * aspect) if aspect < 1 else (1.0 + 6 / aspect, 7), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    if len(P):
        ax.scatter(P[:, 0], P[:, 1], c=col / 255.0, s=1.5, marker=".", linewidths=0)
    ax.scatter(C[:, 0], C[:, 1], s=6, c="0.35", label="database views")
    if pose is not None:
        c = pose.center @ A.T
        view = (pose.R.T @ np.array([0.0, 0.0, 1.0])) @ A.T
        extent = float(np.ptp(C, axis=0).max()) if len(C) > 1 else 1.0
        view = view / max(np.linalg.norm(view), 1e-9) * 0.08 * max(extent, 1.0)
        ax.scatter([c[0]], [c[1]], s=90, c="red", marker="*", zorder=5, label="query camera")
        ax.annotate(
            "",
            xy=(c[0] + view[0], c[1] + view[1]),
            xytext=(c[0], c[1]),
            arrowprops=dict(arrowstyle="->", color="red", lw=2),
            zorder=6,
        )
    ax.set_aspect("equal")
    ax.set_title(f"floor {floor}: {label}", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("m")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
