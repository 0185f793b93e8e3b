"""Request bodies into clouds and options: plain functions, no HTTP objects, no I/O.

Syntax is checked here (JSON, the raw float32 and .npy forms, the field types and the point
limit); what the values mean (finite, in range, enough points, an ordered workspace box, a
non-zero `up`, an opening the gripper has, a bounded collision check) is Detector's to check,
and `detector_refusal` turns its DetectorInputError into the same 422 body.

Memory: a cloud is never built as Python objects. The point limit is enforced from counts taken
on the raw body (brackets for JSON, the length for float32, the header for .npy) before a number
is converted. A JSON body then costs its bytes, one decoded copy, one copy of the cloud's text,
chunk-sized scratch and the float64 numbers (8 bytes for each number of at least 2 characters):
at most 7 times the body size at the peak (bench/bench_service.py measures 4 to 6). A float32
body is used in place (1 time); a .npy body costs at most 1.5 times its size (a float32 copy of
float64 data).
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass
from json.decoder import scanstring

import numpy as np
from pydantic import BaseModel, ValidationError

from model.detector import DetectorInputError

from .errors import MAX_ERRORS, Refusal, invalid
from .formats import (
    PCD,
    PLY,
    PNG,
    back_project,
    check_depth_array,
    read_depth_png,
    read_pcd,
    read_ply,
)
from .schemas import DetectOptions, JsonOptions, QueryOptions

JSON = "application/json"
RAW = "application/octet-stream"
NPY = "application/x-npy"
# Besides the points, a DetectRequest holds at most workspace_min, workspace_max, up, keep_out and
# camera_position: arrays too.
OPTION_ARRAYS = 5


@dataclass(frozen=True)
class Limits:
    """The bounds a request must respect: from the settings and from the loaded model."""

    min_points: int
    max_points: int
    max_opening: float
    max_batch_clouds: int


def media_type(content_type: str, accepted: tuple[str, ...]) -> str:
    """The media type of a Content-Type header if it is one of `accepted`; otherwise 415 naming them."""
    value = content_type.split(";")[0].strip().lower()
    if value not in accepted:
        got = f"'{value}'" if value else "no Content-Type"
        raise Refusal(415, f"unsupported media type: {got}; send one of {', '.join(accepted)}")
    return value


def as_cloud(points) -> np.ndarray:
    """Every form becomes the same float32 (N, 3) array, so equal clouds give equal grasps."""
    return np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))


def check_count(n: int, limits: Limits, loc: list) -> None:
    if n > limits.max_points:
        raise invalid(f"{n} points posted; at most {limits.max_points} are accepted", loc, "too_long")


# --------------------------------------------------------------------------- binary forms


def parse_raw(body, limits: Limits) -> np.ndarray:
    """application/octet-stream: N×3 little-endian float32, row after row (x, y, z)."""
    if len(body) % 12:
        raise Refusal(400, f"body of {len(body)} bytes is not N×3 float32 (a multiple of 12 bytes)")
    check_count(len(body) // 12, limits, ["body"])
    return np.frombuffer(body, dtype="<f4").reshape(-1, 3)


def parse_npy(body, limits: Limits, depth: bool = False) -> np.ndarray:
    """application/x-npy: a .npy file holding one real (N, 3) array (or with `depth`, an (H, W)
    depth image in metres); no pickles.

    The header is checked against the point limit and the data length before anything is
    allocated, so a header that claims a huge shape cannot make the service reserve memory for it.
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
        raise Refusal(400, f"not a readable .npy file: {exc}") from None
    if dtype.hasobject or dtype.kind not in "fiu" or dtype.fields is not None:
        raise invalid(f".npy dtype {dtype} is not a real number type", ["body"], "float_type")
    if depth and len(shape) != 2:
        raise invalid(f".npy array has shape {shape}; a depth image must be (H, W), in metres", ["body"], "shape")
    if not depth and (len(shape) != 2 or shape[1] != 3):
        raise invalid(f".npy array has shape {shape}; it must be (N, 3)", ["body"], "shape")
    count = shape[0] * shape[1]
    check_count(count if depth else shape[0], limits, ["body"])
    if len(body) - f.tell() != count * dtype.itemsize:
        raise Refusal(
            400,
            f".npy data holds {len(body) - f.tell()} bytes; its header {shape} {dtype} needs {count * dtype.itemsize}",
        )
    flat = np.frombuffer(body, dtype=dtype, count=count, offset=f.tell())
    array = flat.reshape(shape, order="F" if fortran else "C")
    return check_depth_array(array) if depth else array


def check_camera_pose(pose) -> None:
    """A camera pose must be a rigid transform: a rotation (to 1e-3) and a last row 0 0 0 1."""
    if pose is None:
        return
    m = np.asarray(pose, dtype=np.float64).reshape(4, 4)
    rotation = m[:3, :3]
    rigid = (
        np.allclose(m[3], [0, 0, 0, 1])
        and np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-3)
        and np.linalg.det(rotation) > 0
    )
    if not rigid:
        raise invalid(
            "camera_pose must be a rigid 4×4 transform, row by row: a rotation (orthonormal, det +1) "
            "and a last row 0 0 0 1",
            ["query", "camera_pose"],
            "value_error",
        )


def parse_depth(kind: str, body, query: QueryOptions, limits: Limits) -> np.ndarray:
    """A depth image (16-bit PNG, or .npy in metres) and the query's camera, as points."""
    missing = [name for name, value in query.intrinsics.items() if value is None]
    if missing:
        raise invalid(
            f"a depth image needs the intrinsics fx, fy, cx, cy as query parameters; missing: {', '.join(missing)}",
            ["query", missing[0]],
            "missing",
        )
    check_camera_pose(query.camera_pose)
    depth = (
        read_depth_png(body, limits.max_points, query.depth_scale)
        if kind == PNG
        else parse_npy(body, limits, depth=True)
    )
    return back_project(depth, query.fx, query.fy, query.cx, query.cy, query.camera_pose)


# --------------------------------------------------------------------------- JSON

_WS = r"[ \t\n\r]*"
_NUMBER = r"(?:-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?|NaN|-?Infinity)"
# A cloud is never matched as one repeated pattern (Python's re keeps hundreds of bytes of state
# per repetition of a group) nor parsed in one call that holds the GIL for long. It is taken in
# chunks of CHUNK_BYTES, cut at commas: each chunk's structure (the text without number
# characters and whitespace) must add up to "[[,,],...,[,,]]", and its numbers are parsed by
# numpy; between chunks the event loop's thread gets the GIL back.
CHUNK_BYTES = 64 * 1024
_NUMBER_CHARS = b"0123456789+-.eENaInfinity \t\n\r"
_BLANK = bytes.maketrans(b"[],", b"   ")
_EMPTY = re.compile(rf"\[{_WS}\]")
_CLOUD_END = re.compile(rf"\]{_WS}\]")  # no point holds an array, so the first "]]" ends a cloud
_POINT = b"[,,],"
# Values other than clouds are small: scalars, short strings or flat arrays of a few numbers.
_SMALL = re.compile(
    rf'(?:{_NUMBER}|true|false|null|"(?:[^"\\]|\\.){{0,256}}"|\[{_WS}(?:{_NUMBER}(?:{_WS},{_WS}{_NUMBER}){{0,15}})?{_WS}\])'
)
_SPACE = re.compile(_WS)
_DECODER = json.JSONDecoder()


def _skip(text: str, i: int) -> int:
    return _SPACE.match(text, i).end()


def _malformed(text: str, i: int, what: str) -> Refusal:
    line = text.count("\n", 0, i) + 1
    return Refusal(
        400,
        f"malformed JSON: {what} at line {line} column {i - (text.rfind(chr(10), 0, i) + 1) + 1} (char {i})",
        [{"loc": ["body", i], "msg": what, "type": "json_invalid"}],
    )


def _common_prefix(a: bytes, b: bytes) -> int:
    """Length of the longest common prefix (binary search over C-speed slice comparisons)."""
    lo, hi = 0, min(len(a), len(b))
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if a[:mid] == b[:mid]:
            lo = mid
        else:
            hi = mid - 1
    return lo


def _cloud_error(text: str, i: int, structure: bytes, loc: list) -> Refusal:
    """Why the cloud at text[i] (reduced to `structure`) is not [[x, y, z], ...], naming the first bad point."""
    row = max(0, _common_prefix(structure, b"[" + _POINT * (len(structure) // len(_POINT) + 1)) - 1) // len(_POINT)
    where = loc + [row]
    name = ".".join(map(str, where[1:]))
    point = structure[1 + row * len(_POINT) :]
    j = _skip(text, i + 1)
    first = text[j : j + 1]
    not_a_point = (row == 0 and first and first in '-0123456789"{tfnNI') or (point[:1] and point[:1] in b'"{rulsf')
    if not_a_point:  # a JSON value where a point [x, y, z] should be
        return invalid(f"invalid body: {name}: Input should be a valid array (a point [x, y, z])", where, "list_type")
    if not point.startswith(b"["):
        return _malformed(text, i, f"{name}: expected a point [x, y, z] or the end of the points")
    close = point.find(b"]")
    items = point[1:close].split(b",") if close > 0 else None
    if items is None:
        return _malformed(text, i, f"{name}: a point is not valid JSON")
    if any(items):
        return invalid(f"invalid body: {name}: Input should be a valid number (each coordinate)", where, "float_type")
    if len(items) == 3:  # a good point: what follows it is wrong
        return _malformed(text, i, f"{name}: expected ',' or ']' after a point")
    words = "at least 3 items" if len(items) < 3 else "at most 3 items"
    return invalid(
        f"invalid body: {name}: a point should have {words} (x, y, z), not {len(items)}",
        where,
        "too_short" if len(items) < 3 else "too_long",
    )


def _cloud(text: str, i: int, limits: Limits, loc: list) -> tuple[np.ndarray, int]:
    """The cloud at text[i], as (N, 3) float64, and the index after it; the limit before numbers."""
    name = ".".join(map(str, loc[1:]))
    if text[i : i + 1] != "[":
        raise invalid(f"invalid body: {name}: Input should be a valid array", loc, "list_type")
    empty = _EMPTY.match(text, i)
    if empty:
        return np.zeros((0, 3)), empty.end()
    end = _CLOUD_END.search(text, i)
    span = (text[i : end.end()] if end else text[i:]).encode("utf-8")
    n = span.count(b"[") - 1
    check_count(n, limits, loc)
    structure, numbers, done, start = [], np.empty(3 * n), 0, 0
    while start < len(span):
        stop = span.find(b",", start + CHUNK_BYTES) if start + CHUNK_BYTES < len(span) else -1
        part = span[start:] if stop < 0 else span[start:stop]
        structure.append(part.translate(None, _NUMBER_CHARS))
        try:
            values = np.fromstring(part.translate(_BLANK), dtype=np.float64, sep=" ") if end else np.zeros(0)
        except ValueError:
            values = None
        if values is not None and done + len(values) <= len(numbers):
            numbers[done : done + len(values)] = values
            done += len(values)
        else:
            done = -1
        start = len(span) if stop < 0 else stop
    structure = b"".join(structure)
    if end is None or structure != b"[" + _POINT * (n - 1) + _POINT[:-1] + b"]":
        raise _cloud_error(text, i, structure, loc)
    if done != len(numbers):
        raise invalid(f"invalid body: {name}: every coordinate must be a JSON number", loc, "float_type")
    return numbers.reshape(n, 3), end.end()


def _clouds(text: str, i: int, limits: Limits) -> tuple[list[np.ndarray], int]:
    """The array of clouds of a BatchRequest; the cloud limit is checked as they are counted."""
    if text[i : i + 1] != "[":
        raise invalid("invalid body: clouds: Input should be a valid array", ["body", "clouds"], "list_type")
    clouds, i = [], _skip(text, i + 1)
    if text[i : i + 1] == "]":
        return clouds, i + 1
    while True:
        if len(clouds) == limits.max_batch_clouds:
            raise invalid(
                f"more than {limits.max_batch_clouds} clouds posted; at most {limits.max_batch_clouds} per batch",
                ["body", "clouds"],
                "too_long",
            )
        cloud, i = _cloud(text, i, limits, ["body", "clouds", len(clouds)])
        clouds.append(cloud)
        i = _skip(text, i)
        if text[i : i + 1] == "]":
            return clouds, i + 1
        if text[i : i + 1] != ",":
            raise _malformed(text, i, "expected ',' or ']' after a cloud")
        i = _skip(text, i + 1)


def _json_object(body, cloud_key: str, limits: Limits) -> tuple[dict, object]:
    """A JSON object as (its small fields, the parsed value of `cloud_key` or None when absent)."""
    # More brackets than points allowed: refuse before decoding (a cheap count, at C speed).
    brackets = body.count(b"[")
    most = (limits.max_points + 1) * (limits.max_batch_clouds if cloud_key == "clouds" else 1) + 1 + OPTION_ARRAYS
    if brackets > most:
        raise invalid(
            f"the body holds {brackets} arrays: more points than the limit of {limits.max_points}"
            + (" per cloud" if cloud_key == "clouds" else ""),
            ["body", cloud_key],
            "too_long",
        )
    try:
        text = body.decode("utf-8")  # bytes or bytearray alike, no intermediate copy
    except UnicodeDecodeError as exc:
        raise Refusal(400, f"malformed JSON: not UTF-8 ({exc.reason} at byte {exc.start})") from None
    i = _skip(text, 0)
    if i == len(text):
        raise _malformed(text, i, "empty body, expected a JSON object")
    if text[i] != "{":
        if _SMALL.match(text, i) or text[i] in "[-0123456789":
            raise invalid("invalid body: Input should be an object", ["body"], "model_type")
        raise _malformed(text, i, "expected a JSON object")
    fields, cloud, i = {}, None, _skip(text, i + 1)
    if text[i : i + 1] == "}":
        i += 1
    else:
        while True:
            if text[i : i + 1] != '"':
                raise _malformed(text, i, "expected a field name in double quotes")
            try:
                key, i = scanstring(text, i + 1)
            except json.JSONDecodeError as exc:
                raise _malformed(text, exc.pos, exc.msg) from None
            i = _skip(text, i)
            if text[i : i + 1] != ":":
                raise _malformed(text, i, "expected ':' after a field name")
            i = _skip(text, i + 1)
            if key == cloud_key:
                cloud, i = _clouds(text, i, limits) if cloud_key == "clouds" else _cloud(text, i, limits, ["body", key])
            else:
                small = _SMALL.match(text, i)
                if small is None:
                    raise invalid(
                        f"invalid body: {key}: expected a number, a boolean, null or a short array of numbers",
                        ["body", key],
                    )
                try:
                    fields[key], i = _DECODER.raw_decode(text, i)
                except json.JSONDecodeError as exc:
                    raise _malformed(text, exc.pos, exc.msg) from None
            i = _skip(text, i)
            if text[i : i + 1] == "}":
                i += 1
                break
            if text[i : i + 1] != ",":
                raise _malformed(text, i, "expected ',' or '}' after a value")
            i = _skip(text, i + 1)
    if _skip(text, i) != len(text):
        raise _malformed(text, _skip(text, i), "extra data after the JSON object")
    return fields, cloud


def _error_items(exc: ValidationError) -> list[dict]:
    return [
        {"loc": ["body", *e["loc"]], "msg": e["msg"], "type": e["type"]}
        for e in exc.errors(include_url=False, include_input=False)[:MAX_ERRORS]
    ]


def _options(fields: dict, model: type[BaseModel] = JsonOptions) -> BaseModel:
    """The body's option fields, validated strictly; 422 naming each invalid one."""
    try:
        return model.model_validate(fields)
    except ValidationError as exc:
        items = _error_items(exc)
        first, n = items[0], exc.error_count()
        where = ".".join(str(p) for p in first["loc"][1:])
        raise Refusal(
            422, f"invalid body ({n} problem{'s' * (n > 1)}); first: {where}: {first['msg']}", items
        ) from None


def _missing(key: str) -> Refusal:
    return invalid(f"invalid body: {key}: Field required", ["body", key], "missing")


def parse_detect(kind: str, body, query: QueryOptions, limits: Limits) -> tuple[DetectOptions, list[np.ndarray]]:
    """POST /detect: options (the JSON body's override the query's) and the one cloud.

    With the intrinsics (fx, fy, cx, cy) given, the body is a depth image: a 16-bit PNG, or a .npy
    (H, W) array in metres. They are refused with any other form, where they would mean nothing.
    """
    depth = kind == PNG or (kind == NPY and any(v is not None for v in query.intrinsics.values()))
    if not depth:
        given = [name for name in ("fx", "fy", "cx", "cy", "camera_pose") if getattr(query, name) is not None]
        if given:
            raise invalid(
                f"{', '.join(given)}: only for depth images (image/png, or application/x-npy with the intrinsics)",
                ["query", given[0]],
                "extra_forbidden",
            )
    if kind == JSON:
        fields, points = _json_object(body, "points", limits)
        if points is None:
            raise _missing("points")
        given = _options(fields)
        opts = query.model_copy(update={k: getattr(given, k) for k in given.model_fields_set})
    elif depth:
        opts, points = query, parse_depth(kind, body, query, limits)
    else:
        readers = {
            RAW: parse_raw,
            NPY: parse_npy,
            PLY: lambda b, lim: read_ply(b, lim.max_points),
            PCD: lambda b, lim: read_pcd(b, lim.max_points),
        }
        opts, points = query, readers[kind](body, limits)
    return opts, [as_cloud(points)]


def parse_batch(body, limits: Limits) -> tuple[DetectOptions, list[np.ndarray]]:
    """POST /detect/batch: the shared options and the clouds (at least one)."""
    fields, clouds = _json_object(body, "clouds", limits)
    if clouds is None:
        raise _missing("clouds")
    if not clouds:
        raise invalid(
            "invalid body: clouds: List should have at least 1 item after validation", ["body", "clouds"], "too_short"
        )
    given = _options(fields)
    return DetectOptions(**{k: getattr(given, k) for k in given.model_fields_set}), [as_cloud(c) for c in clouds]


def detector_kwargs(opts: DetectOptions, max_collision_tests: int) -> dict:
    """DetectOptions as Detector.detect_batch's keyword arguments."""
    return {
        "top_k": opts.top_k,
        "up": tuple(opts.up),
        "workspace": (opts.workspace_min, opts.workspace_max),
        "max_opening": opts.max_opening,
        "collision_check": opts.collision_check,
        "collision_margin": opts.collision_margin,
        "keep_out": opts.keep_out_boxes,
        "max_collision_tests": max_collision_tests,
        "camera_position": opts.camera_position,
        "occlusion_depth": opts.occlusion_depth,
        "antipodal_check": opts.antipodal_check,
        "outline_check": opts.outline_check,
        "complete_hidden": opts.complete_hidden,
    }


def cloud_loc(kind: str, batch: bool, cloud: int | None) -> list:
    """Where a request's cloud is, for an error item."""
    return ["body", "clouds", cloud] if batch else ["body", "points"] if kind == JSON else ["body"]


def detector_refusal(exc: DetectorInputError, kind: str, batch: bool) -> Refusal:
    """Detector's verdict on a request's values as a 422 that points at the field (and point)."""
    if exc.field != "points":
        return invalid(str(exc), [exc.field], exc.kind)
    loc = cloud_loc(kind, batch, exc.cloud)
    message = str(exc)
    if kind == RAW and exc.row is not None:  # NaN, infinite or far-off values: the usual sign of float64 bytes
        message += (
            "; a raw body is read as little-endian float32: float64 data reads as such values, so convert "
            "it to float32, or send it as .npy (application/x-npy), which states its dtype"
        )
    return invalid(message, loc if exc.row is None else loc + [exc.row], exc.kind)
