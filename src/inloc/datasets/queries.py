"""Queries to localize from a path: what ``inloc localize`` / ``inloc ablation --queries`` accept.

``load_queries(path)`` decides what the path is:

* one image file -> one query;
* an InLoc-layout folder (``database/cutouts/`` inside) -> its queries (``query/``, cameras from its
  ``cameras.txt`` when present);
* a kapture dataset (or a folder of them) -> its images as queries;
* an RGB-D frames folder (7-Scenes style) -> its colour frames (``frames`` selection, calibration);
* any other folder -> its ``.jpg`` / ``.jpeg`` / ``.png`` files, sorted by name.

Reference poses are never read here (a query carries only its name, image and camera). Intrinsics:
``intrinsics`` (a 3x3 K file or "fx,fy,cx,cy" at the image size) replaces every query's camera; otherwise a
layout's / dataset's own cameras, and for plain images EXIF or InLoc's iPhone 7 intrinsics scaled
(``inloc.datasets.query_camera``). A query that cannot be read gets ``problem`` set and fails alone.
"""

from __future__ import annotations

from pathlib import Path

from ..config import QueryCameraConfig
from ..errors import InLocError
from .model import Query

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def load_queries(
    path: str | Path,
    intrinsics: str | None = None,
    *,
    frames: str | None = None,
    color_intrinsics: str | None = None,
    depth_intrinsics: str | None = None,
    depth_to_color: str | None = None,
    registered: bool = False,
    skip_bad: bool = False,
    query_camera: QueryCameraConfig | None = None,
) -> list[Query]:
    """The queries at ``path`` (see the module docstring). ``frames`` .. ``skip_bad``: an RGB-D frames
    folder's selection and calibration (as ``inloc.datasets.source.make_spec``; ``intrinsics``, when given,
    is the colour camera's); ``query_camera``: how plain images without intrinsics get a camera."""
    from . import rgbd_frames

    q = Path(path)
    if intrinsics:
        rgbd_frames.parse_intrinsics(intrinsics, 1, 1)  # a bad value (e.g. NaN in the file) stops here, once
    if q.is_file():
        files = [q]
    elif q.is_dir() and (q / "database" / "cutouts").is_dir():
        return _layout_queries(q, intrinsics, query_camera)
    elif q.is_dir():
        found = _dataset_queries(
            q,
            intrinsics,
            query_camera,
            dict(
                frames=frames,
                color_intrinsics=color_intrinsics,
                depth_intrinsics=depth_intrinsics,
                depth_to_color=depth_to_color,
                registered=registered,
                skip_bad=skip_bad,
            ),
        )
        if found is not None:
            return found
        files = sorted(p for p in q.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    else:
        raise InLocError("query path not found", q)
    if not files:
        raise InLocError("no query images found", q)
    return image_queries(files, intrinsics, query_camera)


def image_queries(
    files: list[Path], intrinsics: str | None = None, query_camera: QueryCameraConfig | None = None
) -> list[Query]:
    """One query per image file, named by its file name; an unreadable image gets a query that fails alone
    (``problem``: the reason) instead of stopping the others."""
    from .query_camera import camera_for_file

    out = []
    for f in files:
        try:
            out.append(Query(f.name, f, camera_for_file(f, intrinsics, query_camera)))
        except InLocError as e:
            out.append(Query(f.name, f, None, problem=str(e)))
    return out


def _layout_queries(root: Path, intrinsics: str | None, cfg: QueryCameraConfig | None) -> list[Query]:
    from . import inloc_layout, rgbd_frames
    from .query_camera import check_intrinsics

    qs = inloc_layout.read_inloc_layout(root).queries
    if intrinsics:  # the same plausibility check as every other query camera
        qs = [
            Query(
                x.name,
                x.image_path,
                check_intrinsics(rgbd_frames.parse_intrinsics(intrinsics, x.camera.width, x.camera.height), cfg),
            )
            if x.camera is not None
            else x
            for x in qs
        ]
    # reference poses are dropped; a query without a camera carries its problem (it fails alone)
    return [Query(x.name, x.image_path, x.camera, problem=x.problem) for x in qs]


def _dataset_queries(
    root: Path, intrinsics: str | None, cfg: QueryCameraConfig | None, rgbd: dict
) -> list[Query] | None:
    """A kapture or RGB-D frames folder's queries; None for a folder of another kind (plain images)."""
    from .source import detect_kind, load_source, make_spec

    try:
        kind = detect_kind(root)
    except InLocError:
        return None
    if kind == "kapture":
        from .query_camera import query_camera

        qs = load_source(make_spec(root), as_queries=True).queries
        return [
            Query(
                x.name,
                x.image_path,
                query_camera(x.camera.width, x.camera.height, intrinsics, cfg=cfg)[0] if intrinsics else x.camera,
            )
            for x in qs
        ]
    if kind == "rgbd":
        spec = make_spec(str(root), **rgbd)
        if intrinsics:
            spec.color_intrinsics = intrinsics
        return [Query(x.name, x.image_path, x.camera) for x in load_source(spec, as_queries=True).queries]
    return None
