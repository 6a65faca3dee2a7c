"""``multipart/form-data`` parsed from a body already in memory (issue 26).

The service reads the request body itself (bounded by ``serve.max_upload_mb``, after the queue has admitted
the request) and parses it here with python-multipart's parser, so an upload stays in memory: Starlette's
form parser spools a file part over 1 MB to the temporary directory. Limits: at most ``max_parts`` parts,
a text field at most ``max_field_bytes``; a field given twice, a part without a name or a body that is not
``multipart/form-data`` is an error (``FormError``: the service answers 400 / 422). Nothing here opens a file.
"""

from __future__ import annotations

from dataclasses import dataclass, field


class FormError(ValueError):
    """A body that is not an acceptable form; ``status``: the HTTP status to answer."""

    def __init__(self, text: str, status: int = 400) -> None:
        super().__init__(text)
        self.status = status


@dataclass
class Part:
    name: str
    filename: str | None
    chunks: list = field(default_factory=list)  # memoryviews into the body (no copy until the end)
    size: int = 0


def _decode(b: bytes) -> str:
    try:
        return b.decode("utf-8")
    except UnicodeDecodeError:
        return b.decode("latin-1")


def parse_form(
    body: bytes, content_type: str | None, max_parts: int = 16, max_field_bytes: int = 64 * 1024
) -> tuple[dict[str, str], dict[str, tuple[str, bytes]]]:
    """(text fields by name, files by name as (file name, bytes)) of a ``multipart/form-data`` body."""
    from python_multipart.multipart import MultipartParser, parse_options_header

    ctype, params = parse_options_header(content_type or "")
    if ctype.lower() != b"multipart/form-data":
        raise FormError(
            "expected a multipart/form-data body (an 'image' file field and optional text fields "
            "'intrinsics', 'floor', 'name')",
            422,
        )
    boundary = params.get(b"boundary")
    if not boundary:
        raise FormError("multipart body without a boundary")
    parts: list[Part] = []
    cur: dict = {"hname": b"", "hval": b"", "disp": None, "part": None}

    def on_part_begin():
        if len(parts) >= max_parts:
            raise FormError(f"more than {max_parts} form parts")
        cur.update(hname=b"", hval=b"", disp=None, part=None)

    def on_header_field(data, start, end):
        cur["hname"] += data[start:end]

    def on_header_value(data, start, end):
        cur["hval"] += data[start:end]
        if len(cur["hval"]) > 8192:
            raise FormError("form part header too long")

    def on_header_end():
        if cur["hname"].lower() == b"content-disposition":
            cur["disp"] = cur["hval"]
        cur["hname"], cur["hval"] = b"", b""

    def on_headers_finished():
        _, opts = parse_options_header(cur["disp"] or b"")
        if b"name" not in opts:
            raise FormError('form part without a Content-Disposition "name"')
        fname = opts.get(b"filename")
        cur["part"] = Part(_decode(opts[b"name"]), None if fname is None else _decode(fname))
        parts.append(cur["part"])

    def on_part_data(data, start, end):
        p = cur["part"]
        if p is None:
            raise FormError("form part data before its headers")
        p.chunks.append(memoryview(data)[start:end])
        p.size += end - start
        if p.filename is None and p.size > max_field_bytes:
            raise FormError(f"form field {p.name[:40]!r} is longer than {max_field_bytes} bytes")

    callbacks = {
        "on_part_begin": on_part_begin,
        "on_part_data": on_part_data,
        "on_header_field": on_header_field,
        "on_header_value": on_header_value,
        "on_header_end": on_header_end,
        "on_headers_finished": on_headers_finished,
    }
    try:
        parser = MultipartParser(boundary, callbacks)
        parser.write(body)
        parser.finalize()
    except FormError:
        raise
    except Exception as e:  # python-multipart's own errors: a malformed body
        raise FormError(f"malformed multipart body ({type(e).__name__})") from None
    fields: dict[str, str] = {}
    files: dict[str, tuple[str, bytes]] = {}
    for p in parts:
        if p.name in fields or p.name in files:
            raise FormError(f"form field {p.name[:40]!r} given twice")
        data = b"".join(p.chunks)
        if p.filename is None:
            fields[p.name] = _decode(data)
        else:
            files[p.name] = (p.filename, data)
    return fields, files
