"""Python client of ``inloc serve`` (httpx): ``localize(url, image)`` -> the service's JSON answer.

>>> from inloc.client import localize
>>> r = localize("http://127.0.0.1:8000", "photo.jpg")          # doctest: +SKIP
>>> r["status"], r["pose"]["q_wxyz"], r["pose"]["t"], r["camera_center"]  # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

from .errors import InLocError


class ServiceBusy(InLocError):
    """The service's queue was full (HTTP 503): retry later."""


def _check(resp, url: str):
    if resp.status_code == 200:
        return resp.json()
    try:
        detail = resp.json().get("detail", resp.text)
    except ValueError:
        detail = resp.text
    cls = ServiceBusy if resp.status_code == 503 else InLocError
    raise cls(f"{url} answered {resp.status_code}: {detail}")


def localize(
    url: str,
    image: str | Path | bytes,
    intrinsics: str | tuple[float, float, float, float] | None = None,
    floor: str | None = None,
    name: str | None = None,
    timeout_s: float = 300.0,
    client=None,
) -> dict:
    """POST ``image`` (a file path or encoded bytes) to ``url``/localize. ``intrinsics``: "fx,fy,cx,cy" or a
    4-tuple (pixels of this image). Returns the JSON answer (``status``, ``pose`` world->camera as
    ``q_wxyz`` + ``t``, ``camera_center``, ``database_image``, ``inliers``, ...). Raises InLocError for a
    4xx/5xx answer (ServiceBusy for 503)."""
    import httpx

    if isinstance(image, (str, Path)):
        p = Path(image)
        if not p.is_file():
            raise InLocError("image file not found", p)
        data, fname = p.read_bytes(), p.name
    else:
        data, fname = bytes(image), name or "query.jpg"
    form = {}
    if intrinsics is not None:
        form["intrinsics"] = intrinsics if isinstance(intrinsics, str) else ",".join(f"{v:.10g}" for v in intrinsics)
    if floor is not None:
        form["floor"] = floor
    if name is not None:
        form["name"] = name
    endpoint = url.rstrip("/") + "/localize"
    own = client is None
    c = httpx.Client(timeout=timeout_s) if own else client
    try:
        resp = c.post(endpoint, files={"image": (fname, data, "application/octet-stream")}, data=form)
    except httpx.HTTPError as e:
        raise InLocError(f"cannot reach {endpoint}: {e}") from None
    finally:
        if own:
            c.close()
    return _check(resp, endpoint)


def get_json(url: str, path: str, timeout_s: float = 30.0) -> dict:
    """GET ``url``/``path`` (``health``, ``map``) as JSON."""
    import httpx

    endpoint = url.rstrip("/") + "/" + path.lstrip("/")
    try:
        resp = httpx.get(endpoint, timeout=timeout_s)
    except httpx.HTTPError as e:
        raise InLocError(f"cannot reach {endpoint}: {e}") from None
    return _check(resp, endpoint)
