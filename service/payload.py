"""Reading request bodies: the size limit, and the JSON, raw float32 and .npy forms of a cloud."""

from __future__ import annotations

import io

import numpy as np
from pydantic import BaseModel, ValidationError
from starlette.requests import Request

from .inference import ServiceError

JSON = "application/json"
RAW = "application/octet-stream"
NPY = "application/x-npy"
MAX_ERRORS = 10  # a cloud of a million NaNs should not echo a million errors


def media_type(request: Request, accepted: tuple[str, ...]) -> str:
    """The request's media type if it is one of `accepted`; otherwise 415 naming them."""
    value = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if value not in accepted:
        got = f"'{value}'" if value else "no Content-Type"
        raise ServiceError(415, f"unsupported media type: {got}; send one of {', '.join(accepted)}")
    return value


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, refused with 413 as soon as it is known to exceed `limit` bytes.

    A declared Content-Length over the limit is refused before a byte of the body is read; a
    chunked body is counted while it streams in.
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.isdigit():
            raise ServiceError(400, f"invalid Content-Length header: {declared!r}")
        if int(declared) > limit:
            raise ServiceError(413, f"body of {int(declared)} bytes exceeds the limit of {limit} bytes; send fewer points or use {RAW}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise ServiceError(413, f"body exceeds the limit of {limit} bytes; send fewer points or use {RAW}")
        chunks.append(chunk)
    return b"".join(chunks)


def _error_items(exc: ValidationError) -> list[dict]:
    return [
        {"loc": ["body", *e["loc"]], "msg": e["msg"], "type": e["type"]}
        for e in exc.errors(include_url=False, include_input=False)[:MAX_ERRORS]
    ]


def parse_json(body: bytes, model: type[BaseModel]) -> BaseModel:
    """Validate a JSON body: 400 when it is not JSON at all, 422 naming each invalid field."""
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        items = _error_items(exc)
        if items and items[0]["type"] == "json_invalid":
            raise ServiceError(400, f"malformed JSON: {items[0]['msg']}", items) from None
        first = items[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ServiceError(422, f"invalid body ({exc.error_count()} problem{'s' * (exc.error_count() > 1)}); first: {where}: {first['msg']}", items) from None


def parse_raw(body: bytes) -> np.ndarray:
    """application/octet-stream: N×3 little-endian float32, row after row (x, y, z)."""
    if len(body) % 12:
        raise ServiceError(400, f"body of {len(body)} bytes is not N×3 float32 (a multiple of 12 bytes)")
    return np.frombuffer(body, dtype="<f4").reshape(-1, 3)


def parse_npy(body: bytes) -> np.ndarray:
    """application/x-npy: a .npy file holding one real (N, 3) array; no pickles.

    The header is checked against the data length before anything is allocated, so a header that
    claims a huge shape cannot make the service reserve memory for it.
    """
    f = io.BytesIO(body)
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except (ValueError, EOFError, SyntaxError, TypeError) as exc:
        raise ServiceError(400, f"not a readable .npy file: {exc}") from None
    if dtype.hasobject or dtype.kind not in "fiu" or dtype.fields is not None:
        raise ServiceError(422, f".npy dtype {dtype} is not a real number type", [{"loc": ["body"], "msg": "dtype", "type": "float_type"}])
    if len(shape) != 2 or shape[1] != 3:
        raise ServiceError(422, f".npy array has shape {shape}; it must be (N, 3)", [{"loc": ["body"], "msg": "shape", "type": "shape"}])
    count = shape[0] * 3
    if len(body) - f.tell() != count * dtype.itemsize:
        raise ServiceError(400, f".npy data holds {len(body) - f.tell()} bytes; its header {shape} {dtype} needs {count * dtype.itemsize}")
    flat = np.frombuffer(body, dtype=dtype, count=count, offset=f.tell())
    return flat.reshape(shape, order="F" if fortran else "C")


def as_cloud(points) -> np.ndarray:
    """Every form becomes the same float32 (N, 3) array, so equal clouds give equal grasps."""
    return np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
