"""Static HTML report of a localization run (the paper's qualitative columns, Fig. 4).

Per query: the query image, the chosen database image with the PnP inlier matches drawn, the view
synthesized from the estimated pose, the DensePV error map, and the pose error (failures and rejections
too, with their reason). A summary with recall curves (one line per method) and the recall table.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402

from ..datasets.imageio import write_rgb, write_text  # noqa: E402
from ..geometry import Pose, pose_error  # noqa: E402
from .metrics import EvalReport, evaluate, format_table  # noqa: E402
from .plots import plot_recall_curves  # noqa: E402

if TYPE_CHECKING:
    from ..localizer import Localizer
    from ..results import LocalizationResult

THUMB_W = 320


def _thumb(img: np.ndarray, width: int = THUMB_W) -> np.ndarray:
    h, w = img.shape[:2]
    return cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def draw_matches(
    q_img: np.ndarray, db_img: np.ndarray, q_xy: np.ndarray | None, db_xy: np.ndarray | None, max_lines: int = 150
) -> np.ndarray:
    """Query | database side by side (each THUMB_W wide) with inlier matches as green lines/dots."""
    a, b = _thumb(q_img), _thumb(db_img)
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1] :] = b
    if q_xy is not None and db_xy is not None and len(q_xy) and len(db_xy) == len(q_xy):
        sa, sb = a.shape[1] / q_img.shape[1], b.shape[1] / db_img.shape[1]
        pick = np.linspace(0, len(q_xy) - 1, min(max_lines, len(q_xy))).astype(int)
        for (x1, y1), (x2, y2) in zip(q_xy[pick] * sa, db_xy[pick] * sb):
            p1, p2 = (int(x1), int(y1)), (int(x2 + a.shape[1]), int(y2))
            cv2.line(canvas, p1, p2, (0, 200, 0), 1, cv2.LINE_AA)
            cv2.circle(canvas, p1, 2, (0, 255, 0), -1)
            cv2.circle(canvas, p2, 2, (0, 255, 0), -1)
    return canvas


def error_map_image(err: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Per-descriptor distances (NaN = no 3D) -> colour image (black = no 3D)."""
    w, h = size
    if err.size == 0 or not np.isfinite(err).any():
        return np.zeros((h, w, 3), np.uint8)
    e = np.nan_to_num(np.clip(err / max(np.nanpercentile(err, 99), 1e-6), 0, 1), nan=0.0)
    rgb = (matplotlib.colormaps["jet"](e)[..., :3] * 255).astype(np.uint8)
    rgb[~np.isfinite(err)] = 0
    return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_NEAREST)


def _query_panels(r: "LocalizationResult", loc: "Localizer", qimg: np.ndarray, out: Path) -> dict[str, str]:
    """Write the per-query PNGs; returns {column: relative path}."""
    from ..verify.pv import pv_score
    from ..verify.render import render_camera, render_points

    files = {}
    stem = "".join(c if c.isalnum() else "_" for c in r.query)
    write_rgb(out / f"{stem}_query.png", _thumb(qimg))
    files["query"] = f"img/{stem}_query.png"
    if r.db_name is None or r.pose is None:
        return files
    d = loc.dataset.db_by_name()[r.db_name]
    write_rgb(out / f"{stem}_matches.png", draw_matches(qimg, d.load_image(), r.inlier_q_xy, r.inlier_db_xy))
    files["matches"] = f"img/{stem}_matches.png"
    cam = r.camera or loc.dataset.queries[0].camera
    rcam = render_camera(cam, loc.config.pv)
    xyz, rgb = loc.points_for(d, r.pose)
    rend = render_points(xyz, rgb, r.pose, rcam, loc.config.pv.splat)
    write_rgb(out / f"{stem}_synth.png", _thumb(rend.rgb))
    files["synth"] = f"img/{stem}_synth.png"
    pv = pv_score(cv2.resize(qimg, (rcam.width, rcam.height), interpolation=cv2.INTER_AREA), rend, loc.config.pv)
    write_rgb(
        out / f"{stem}_error.png", error_map_image(pv.error_map, (THUMB_W, round(THUMB_W * rcam.height / rcam.width)))
    )
    files["error"] = f"img/{stem}_error.png"
    return files


def write_report(
    results: list["LocalizationResult"],
    loc: "Localizer",
    reference: dict[str, Pose],
    floors: dict[str, str],
    out_dir: str | Path,
    methods: dict[str, EvalReport] | None = None,
    max_queries: int = 60,
    query_images: dict[str, Path] | None = None,
) -> Path:
    """Write ``out_dir/index.html`` (+ ``img/``). ``query_images`` maps query names to files when the
    localizer's dataset does not hold the queries."""
    out = Path(out_dir)
    img_dir = out / "img"
    img_dir.mkdir(parents=True, exist_ok=True)
    est = {r.query: (r.pose if r.localized else None) for r in results}
    methods = dict(methods or {})
    if reference and not methods:
        methods[loc.config.name] = evaluate(est, reference, floors, loc.config.evaluation)
    summary = ""
    if methods:
        plot_recall_curves(methods, img_dir / "recall.png")
        tables = "".join(
            f"<h3>{html.escape(n)}</h3><pre>{html.escape(format_table(m))}</pre>" for n, m in methods.items()
        )
        summary = f'<img src="img/recall.png" width="560"><div>{tables}</div>'
    paths = dict(query_images or {})
    paths.update({q.name: q.image_path for q in loc.dataset.queries})
    rows = []
    for r in results[:max_queries]:
        if r.query not in paths:
            continue
        from ..datasets.imageio import read_rgb

        try:
            # at the size the run used (image.max_side): inliers and the pose refer to those pixels
            max_side = max(r.camera.width, r.camera.height) if r.camera is not None else None
            panels = _query_panels(r, loc, read_rgb(paths[r.query], max_side), img_dir)
        except Exception as e:  # a report never dies because one query cannot be drawn
            panels = {"note": f"cannot draw: {e}"}
        if r.query in reference and r.pose is not None:
            dp, dr = pose_error(reference[r.query], r.pose)
            err = f"{dp:.2f} m, {dr:.1f}&deg;"
        else:
            err = "no reference" if r.query not in reference else "no pose"
        best = next((c for c in r.candidates if c.db_name == r.db_name), None)
        ev = f"inliers {best.n_inliers} (ratio {best.inlier_ratio:.2f}), PV {best.pv_score:.3f}" if best else ""
        cell = lambda k: f'<img src="{panels[k]}">' if k in panels else "&ndash;"  # noqa: E731
        rows.append(
            f"<tr class='{r.status}'><td><b>{html.escape(r.query)}</b><br>{r.status}"
            f"<br>{html.escape(r.reason or '')}<br>{err}<br>{html.escape(panels.get('note', ''))}<br><small>{ev}<br>db: {html.escape(r.db_name or '-')}"
            f"</small></td><td>{cell('query')}</td><td>{cell('matches')}</td><td>{cell('synth')}</td>"
            f"<td>{cell('error')}</td></tr>"
        )
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>inloc report</title>
<style>body{{font-family:sans-serif;margin:20px}} td{{vertical-align:top;padding:4px}}
tr.localized td:first-child{{background:#e6ffe6}} tr.rejected td:first-child{{background:#fff3cd}}
tr.failed td:first-child{{background:#ffe0e0}} img{{max-width:640px}}</style></head><body>
<h1>inloc localization report</h1><p>{len(results)} queries: {sum(r.localized for r in results)} localized,
{sum(r.status == "rejected" for r in results)} rejected, {sum(r.status == "failed" for r in results)} failed.
Preset: {html.escape(loc.config.name)}.</p>{summary}
<h2>Per query</h2><table><tr><th>query</th><th>query image</th><th>best database image + inlier matches</th>
<th>synthesized view</th><th>DensePV error map</th></tr>{"".join(rows)}</table></body></html>"""
    write_text(out / "index.html", page)
    return out / "index.html"
