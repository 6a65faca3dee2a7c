"""Queries to localize from a path: what ``inloc localize`` / ``inloc ablation --queries`` accept.

``load_queries(path)`` decides what the path is:

* one image file -> one query;
* an InLoc-layout folder (``database/cutouts/`` inside) -> its queries (``query/``, cameras from its
  ``cameras.txt`` when present);
* a kapture dataset (or a folder of them) -> its images as queries;
* an RGB-D frames folder (7-Scenes style) -> its colour frames (``frames`` selection, calibration);
* any other folder -> its images (``.jpg`` / ``.jpeg`` / ``.png`` / ``.heic`` / ``.heif`` / ``.gif``), sorted by
  name; every other entry is listed in the returned list's ``skipped`` with the reason (not an image; a
  subfolder, unless ``recursive``: then its images are queries named by their path below the folder).

Reference poses are never read here (a query carries only its name, image and camera). Intrinsics:
``intrinsics`` (a 3x3 K file or "fx,fy,cx,cy" at the image size, or an hloc ``queries_with_intrinsics.txt``:
one camera per query name, ``hloc_intrinsics``) replaces every query's camera; otherwise a
layout's / dataset's own cameras, and for plain images EXIF or InLoc's iPhone 7 intrinsics scaled
(``inloc.datasets.query_camera``). A query that cannot be read gets ``problem`` set and fails alone. Each
query's ``camera_source`` says where its camera came from: given | exif | layout | dataset | 7scenes | default.
"""

from __future__ import annotations

from pathlib import Path

from ..config import QueryCameraConfig
from ..errors import InLocError
from ..geometry import Camera
from .imageio import IMAGE_SUFFIXES
from .model import Query

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


class QueryList(list):
    """The queries (a list) and ``skipped``: (entry name, reason) of each folder entry that is not a query."""

    def __init__(self, queries=(), skipped: list[tuple[str, str]] | None = None) -> None:
        super().__init__(queries)
        self.skipped = list(skipped or [])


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
    camera: str | None = None,
    recursive: bool = False,
) -> QueryList:
    """The queries at ``path`` (see the module docstring). ``frames`` .. ``skip_bad``, ``camera``: an RGB-D
    frames folder's selection and calibration (as ``inloc.datasets.source.make_spec``; ``intrinsics``, when
    given, is the colour camera's); ``query_camera``: how plain images without intrinsics get a camera;
    ``recursive``: a plain folder's subfolders too."""
    from . import rgbd_frames

    q = Path(path)
    per_name = hloc_intrinsics(intrinsics) if intrinsics and is_hloc_intrinsics(intrinsics) else None
    if intrinsics and per_name is None:
        rgbd_frames.parse_intrinsics(intrinsics, 1, 1)  # a bad value (e.g. NaN in the file) stops here, once
    skipped: list[tuple[str, str]] = []
    if q.is_file():
        files, names = [q], [q.name]
    elif q.is_dir() and (q / "database" / "cutouts").is_dir():
        return QueryList(_layout_queries(q, intrinsics, query_camera, per_name))
    elif q.is_dir():
        rgbd = dict(
            frames=frames,
            color_intrinsics=color_intrinsics,
            depth_intrinsics=depth_intrinsics,
            depth_to_color=depth_to_color,
            registered=registered,
            skip_bad=skip_bad,
            camera=camera,
        )
        if per_name is not None and _dataset_kind(q) is not None:
            raise InLocError(
                "hloc intrinsics (one camera per query name) apply to image folders and InLoc "
                "layouts, not to a kapture or RGB-D frames folder",
                intrinsics,
            )
        found = _dataset_queries(q, intrinsics, query_camera, rgbd)
        if found is not None:
            return QueryList(found)
        files, skipped = list_images(q, recursive)
        names = [f.relative_to(q).as_posix() for f in files]
    else:
        raise InLocError("query path not found", q)
    if not files:
        why = "".join(f"\n  skipped {n}: {r}" for n, r in skipped[:20])
        raise InLocError("no query images found (" + ", ".join(IMAGE_SUFFIXES) + ")" + why, q)
    if per_name is not None:
        return QueryList(_hloc_image_queries(files, names, per_name, query_camera), skipped)
    return QueryList(image_queries(files, intrinsics, query_camera, names), skipped)


def list_images(
    folder: Path, recursive: bool = False, _top: Path | None = None
) -> tuple[list[Path], list[tuple[str, str]]]:
    """(image files, [(entry, reason)] of the others) of ``folder``, sorted by name; subfolders are walked
    with ``recursive``, else each is one skipped entry."""
    top = _top or folder
    files, skipped = [], []
    for p in sorted(folder.iterdir()):
        rel = p.relative_to(top).as_posix()
        if p.is_dir():
            if recursive:
                f, s = list_images(p, True, top)
                files += f
                skipped += s
            else:
                skipped.append((rel + "/", "a folder (pass --recursive to include its images)"))
        elif p.suffix.lower() in IMAGE_SUFFIXES:
            files.append(p)
        else:
            skipped.append((rel, "not an image (" + ", ".join(IMAGE_SUFFIXES) + ")"))
    return files, skipped


def image_queries(
    files: list[Path],
    intrinsics: str | None = None,
    query_camera: QueryCameraConfig | None = None,
    names: list[str] | None = None,
) -> list[Query]:
    """One query per image file, named by its file name (or ``names``); an unreadable image gets a query
    that fails alone (``problem``: the reason) instead of stopping the others."""
    from .query_camera import camera_and_source_for_file

    out = []
    for f, name in zip(files, names or [f.name for f in files]):
        try:
            cam, source = camera_and_source_for_file(f, intrinsics, query_camera)
            out.append(Query(name, f, cam, camera_source=source))
        except InLocError as e:  # the message without the path: the query's path is added when it fails
            out.append(Query(name, f, None, problem=e.message))
    return out


# ------------------------------------------------------------------------------ hloc interop
def is_hloc_intrinsics(path: str | Path) -> bool:
    """Whether ``path`` is a text file in hloc's ``queries_with_intrinsics.txt`` format
    (``name MODEL width height params...`` per line) rather than a 3x3 K matrix."""
    p = Path(str(path))
    try:
        if not p.is_file() or p.stat().st_size > 64 << 20:
            return False
        for line in p.read_text(errors="replace").splitlines():
            t = line.split()
            if t and not t[0].startswith("#"):
                return len(t) >= 5 and t[1].isupper() and t[1].replace("_", "").isalpha()
    except OSError:
        return False
    return False


def hloc_intrinsics(path: str | Path) -> dict[str, Camera | str]:
    """hloc ``queries_with_intrinsics.txt`` -> {query name: Camera, or the reason it cannot be used}.
    PINHOLE (fx fy cx cy) and SIMPLE_PINHOLE (f cx cy) are read; a distorted model (SIMPLE_RADIAL, OPENCV,
    ...) is refused with the reason (InLoc's pose solver assumes undistorted pixels). COLMAP's principal
    point convention (pixel centres at integers + 0.5) is kept: cx, cy are as written."""
    import math

    p = Path(str(path))
    out: dict[str, Camera | str] = {}
    for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
        t = line.split()
        if not t or t[0].startswith("#"):
            continue
        if len(t) < 5:
            raise InLocError(f"line {i}: expected 'name MODEL width height params...', got {line.strip()[:80]!r}", p)
        name, model = t[0], t[1]
        try:
            w, h = int(t[2]), int(t[3])
            params = [float(v) for v in t[4:]]
        except ValueError:
            raise InLocError(f"line {i}: width, height and params must be numbers: {line.strip()[:80]!r}", p) from None
        if w <= 0 or h <= 0 or not all(math.isfinite(v) for v in params):
            raise InLocError(f"line {i}: bad size or NaN/inf parameters: {line.strip()[:80]!r}", p)
        need = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4}.get(model)
        if need is None:
            out[name] = (
                f"camera model {model} of {p.name} line {i} has lens distortion: not supported "
                f"(only {' / '.join(PINHOLE_MODELS)}; undistort the images first)"
            )
        elif len(params) != need:
            raise InLocError(f"line {i}: {model} takes {need} parameters, got {len(params)}", p)
        elif model == "SIMPLE_PINHOLE":
            out[name] = Camera(params[0], params[0], params[1], params[2], w, h)
        else:
            out[name] = Camera(*params, w, h)
    if not out:
        raise InLocError("no cameras in this hloc intrinsics file", p)
    return out


def _hloc_lookup(per_name: dict, name: str) -> Camera | str | None:
    if name in per_name:
        return per_name[name]
    base = Path(name).name  # hloc names are paths below its image folder: match by file name when unique
    hits = [v for k, v in per_name.items() if Path(k).name == base]
    return hits[0] if len(hits) == 1 else None


def _hloc_image_queries(
    files: list[Path], names: list[str], per_name: dict, cfg: QueryCameraConfig | None
) -> list[Query]:
    out = []
    for f, name in zip(files, names):
        cam = _hloc_lookup(per_name, name)
        if isinstance(cam, str):
            out.append(Query(name, f, None, problem=cam))
        else:  # not in the file: the rule for plain images (EXIF or the default camera)
            out += image_queries([f], cam, cfg, [name])
    return out


def _layout_queries(
    root: Path, intrinsics: str | None, cfg: QueryCameraConfig | None, per_name: dict | None = None
) -> list[Query]:
    from . import inloc_layout, rgbd_frames
    from .query_camera import check_intrinsics

    qs = inloc_layout.read_inloc_layout(root).queries
    out = []
    for x in qs:  # reference poses are dropped; a query without a camera carries its problem (it fails alone)
        cam, source, problem = x.camera, x.camera_source, x.problem
        if intrinsics and cam is not None:  # the same plausibility check as every other query camera
            try:
                if per_name is not None:
                    given = _hloc_lookup(per_name, x.name)
                    if isinstance(given, str):
                        cam, source, problem = None, None, given
                    elif given is not None:
                        cam, source = check_intrinsics(given.scaled(cam.width, cam.height), cfg), "given"
                else:
                    cam = check_intrinsics(rgbd_frames.parse_intrinsics(intrinsics, cam.width, cam.height), cfg)
                    source = "given"
            except InLocError as e:
                if per_name is None:
                    raise
                cam, source, problem = None, None, e.message
        out.append(Query(x.name, x.image_path, cam, problem=problem, camera_source=source))
    return out


def _dataset_kind(root: Path) -> str | None:
    from .source import detect_kind

    try:
        return detect_kind(root)
    except InLocError:
        return None


def _dataset_queries(
    root: Path, intrinsics: str | None, cfg: QueryCameraConfig | None, rgbd: dict
) -> list[Query] | None:
    """A kapture or RGB-D frames folder's queries; None for a folder of another kind (plain images)."""
    from .source import load_source, make_spec

    kind = _dataset_kind(root)
    if kind == "kapture":
        from .query_camera import query_camera

        qs = load_source(make_spec(root), as_queries=True).queries
        return [
            Query(
                x.name,
                x.image_path,
                query_camera(x.camera.width, x.camera.height, intrinsics, cfg=cfg)[0] if intrinsics else x.camera,
                camera_source="given" if intrinsics else "dataset",
            )
            for x in qs
        ]
    if kind == "rgbd":
        spec = make_spec(str(root), **rgbd)
        if intrinsics:
            spec.color_intrinsics = intrinsics
        source = "given" if spec.color_intrinsics else (spec.camera or "7scenes")
        return [
            Query(x.name, x.image_path, x.camera, camera_source=source)
            for x in load_source(spec, as_queries=True).queries
        ]
    return None
