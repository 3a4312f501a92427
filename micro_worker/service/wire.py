"""The wire schema between the macro server and the micro workers (msgpack, versioned).

Every message is a msgpack map with the envelope ``{"v": WIRE_VERSION, "kind": <kind>}`` and
the fields of its kind below.  numpy arrays travel as ``{"__nd__": 1, "dtype": "<f8",
"shape": [...], "data": <bytes>}`` (little-endian, C order, only :data:`DTYPES`).  Decoding
validates everything: a message of another version, an unknown kind, a missing or mistyped
field, an array of the wrong shape or dtype, a non-finite F — each raises :class:`WireError`
naming the field and what is admissible.

Kinds
-----
``solve`` (server → worker, the payload of a query on ``keys.worker_solve(id)``)
    job : str, the job's folder in the store, relative (``a-z A-Z 0-9 _ . -`` segments)
    request : str, unique id of this attempt of a batch (hex, 8–64 characters)
    step : int ≥ 0, the committed step the RVE states are restored from
    points : (k,) int64 Gauss-point indices, distinct, ≥ 0, 1 ≤ k ≤ MAX_POINTS
    F : (k, 2, 2) float64, finite, det F > 0, principal stretches in [1/100, 100]
    (:data:`micro_worker.limits.MAX_STRETCH`)
    tangent : bool, also return A = ∂P/∂F
    persist : bool, write the trial states to the store now (else the worker holds them in
    memory until a ``persist`` asks for them: most iterations' trial states are never
    committed, and the write would cost more than the transport)
``solve_reply`` (worker → server)
    request, worker : str
    points : (k,) int64, as requested
    P, sigma : (k, 2, 2) float64;  A : (k, 2, 2, 2, 2) float64 or None
    status, iterations, contacts, n_particles : (k,) int64;  fallbacks : (k,) bool
    predicted : (k,) bool, the relaxation's predictor was accepted without iterations
    (optional within version 2: a reply without it reads as all False)
    path_springs : (k,) bool, a per-increment relaxation went on with per-iteration springs
    (optional within version 2, as ``predicted``)
    trial, trial_sha256 : str, the file holding the trial states (relative to the job's RVE
    store) and its checksum — or both None: the worker holds them under ``request``
    timing : {"restore_s", "relax_s", "write_s", "wall_s"} floats; cache_hits, cache_misses : int
``persist`` (server → worker, a query on the same key, when a load step is accepted)
    job : str;  requests : list of 1 ≤ n ≤ MAX_POINTS request ids of ``solve`` messages this
    worker answered with held trial states
``persist_reply`` (worker → server)
    worker : str;  files : {request: [file, sha256]} for the requests it held (now written;
    several requests may name the same file, which then holds all their points);
    missing : [request, …] those it no longer holds (evicted, restarted) — the server
    recomputes them.  The worker then forgets every trial state it held for the job.
``error`` (worker → server, also sent as a zenoh error reply)
    request : str or None (None when the request could not be read), worker : str,
    error : str, the reason, naming the field;  field : str or None;
    retry : bool, another worker may succeed (the worker was leaving, an I/O error)
``progress`` (server → anyone, published on ``keys.job_progress(job)``)
    job : str, and the fields of :class:`macro_server.job.Progress`
"""

from __future__ import annotations

import math
import re
from typing import Any

import msgpack
import numpy as np

from micro_worker.limits import MAX_STRETCH, overstretched

WIRE_VERSION = 2
MAX_POINTS = 100_000  # Gauss points in one batch
MAX_MESSAGE_BYTES = 256 << 20  # what a worker accepts (a batch of 100 000 points is ~40 MB)
DTYPES = {"<f8": np.float64, "<i8": np.int64, "|b1": np.bool_}
KINDS = ("solve", "solve_reply", "persist", "persist_reply", "error", "progress")
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_REQUEST = re.compile(r"^[0-9a-f]{8,64}$")


class WireError(ValueError):
    """A message that does not follow the wire schema; ``field`` names the culprit."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field = field


# ------------------------------------------------------------------ arrays
def _pack_default(obj):
    if isinstance(obj, np.ndarray):
        array = np.ascontiguousarray(obj)
        code = (
            array.dtype.newbyteorder("<").str if array.dtype.byteorder != "|" else array.dtype.str
        )
        if code not in DTYPES:
            raise TypeError(
                f"wire: arrays of dtype {array.dtype} are not sent (only {sorted(DTYPES)})"
            )
        return {
            "__nd__": 1,
            "dtype": code,
            "shape": list(array.shape),
            "data": array.astype(code, copy=False).tobytes(),
        }
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    raise TypeError(f"wire: cannot encode {type(obj).__name__}")


def _array_hook(obj):
    if obj.get("__nd__") != 1:
        return obj
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype not in DTYPES:
        raise WireError("array.dtype", f"{dtype!r} is not one of {sorted(DTYPES)}")
    if not (
        isinstance(shape, list)
        and all(isinstance(n, int) and n >= 0 for n in shape)
        and len(shape) <= 8
    ):
        raise WireError("array.shape", f"{shape!r} is not a list of at most 8 sizes >= 0")
    if not isinstance(data, bytes) or len(data) != math.prod(shape) * np.dtype(dtype).itemsize:
        raise WireError(
            "array.data",
            f"{len(data) if isinstance(data, bytes) else type(data).__name__}"
            f" bytes do not hold a {dtype} array of shape {shape}",
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape).astype(DTYPES[dtype])


def encode(kind: str, **fields) -> bytes:
    """The msgpack bytes of a message of ``kind`` (fields are not validated here)."""
    if kind not in KINDS:
        raise ValueError(f"kind: {kind!r} is not one of {list(KINDS)}")
    return msgpack.packb(
        {"v": WIRE_VERSION, "kind": kind, **fields}, default=_pack_default, use_bin_type=True
    )


def decode(payload) -> dict[str, Any]:
    """Decode and validate a message; returns its fields (with ``kind``). Raises WireError."""
    if hasattr(payload, "to_bytes"):  # zenoh.ZBytes
        payload = payload.to_bytes()
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("payload", f"expected bytes, got {type(payload).__name__}")
    if len(payload) > MAX_MESSAGE_BYTES:
        raise WireError("payload", f"{len(payload)} bytes exceed the limit of {MAX_MESSAGE_BYTES}")
    try:
        message = msgpack.unpackb(
            bytes(payload), raw=False, object_hook=_array_hook, strict_map_key=True
        )
    except WireError:
        raise
    except Exception as exc:  # msgpack raises several types for garbage
        raise WireError("payload", f"not a msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(message, dict):
        raise WireError("payload", f"expected a map, got {type(message).__name__}")
    version = message.get("v")
    # 2.0 == 2 and True == 1 in Python: the version must be the integer itself
    if type(version) is not int or version != WIRE_VERSION:
        raise WireError(
            "v", f"wire version {version!r} is not supported (this side speaks {WIRE_VERSION})"
        )
    kind = message.get("kind")
    if kind not in KINDS:
        raise WireError("kind", f"{kind!r} is not one of {list(KINDS)}")
    _VALIDATORS[kind](message)
    return message


# ------------------------------------------------------------------ validation
def _field(message, name, types, what):
    if name not in message:
        raise WireError(name, f"missing (expected {what})")
    value = message[name]
    if not isinstance(value, types) or (isinstance(value, bool) and bool not in _as_tuple(types)):
        raise WireError(name, f"expected {what}, got {type(value).__name__}")
    return value


def _as_tuple(types):
    return types if isinstance(types, tuple) else (types,)


def _array(message, name, dtype, shape):
    value = _field(message, name, np.ndarray, f"a {np.dtype(dtype).name} array of shape {shape}")
    if value.dtype != dtype:
        raise WireError(name, f"dtype {value.dtype} is not {np.dtype(dtype).name}")
    if value.ndim != len(shape) or any(
        s is not None and s != n for s, n in zip(shape, value.shape)
    ):
        raise WireError(
            name, f"shape {value.shape} is not {tuple('k' if s is None else s for s in shape)}"
        )
    return value


def job_name(value: str, field: str = "job") -> str:
    """Validate a job's folder name relative to the store: segments of ``[A-Za-z0-9_.-]``,
    no ``.`` or ``..`` segment, no absolute path (it can never escape the store)."""
    if not isinstance(value, str) or not value:
        raise WireError(field, "expected a non-empty relative path")
    parts = value.split("/")
    if len(parts) > 8 or any(not _NAME.match(p) or p in (".", "..") for p in parts):
        raise WireError(
            field,
            f"{value!r} is not a relative path of 1–8 segments of "
            "letters, digits, '_', '.', '-' (no '.' or '..' segment)",
        )
    return value


def _validate_solve(m):
    job_name(_field(m, "job", str, "the job's store folder"))
    _request_id(_field(m, "request", str, "a hex request id"), "request")
    step = _field(m, "step", int, "a committed step index >= 0")
    if step < 0:
        raise WireError("step", f"{step} is not >= 0")
    points = _array(m, "points", np.int64, (None,))
    k = points.shape[0]
    if not 1 <= k <= MAX_POINTS:
        raise WireError("points", f"{k} points; admissible 1..{MAX_POINTS}")
    if points.min() < 0 or np.unique(points).size != k:
        raise WireError("points", "indices must be distinct and >= 0")
    F = _array(m, "F", np.float64, (k, 2, 2))
    if not np.all(np.isfinite(F)) or np.any(np.linalg.det(F) <= 0.0):
        raise WireError("F", "every F must be finite with det F > 0")
    stretched = np.flatnonzero(overstretched(F))
    if stretched.size:
        raise WireError(
            "F",
            f"the principal stretches of every F must lie in [1/{MAX_STRETCH:g}, "
            f"{MAX_STRETCH:g}] (point {int(points[stretched[0]])} is outside)",
        )
    _field(m, "tangent", bool, "a bool")
    _field(m, "persist", bool, "a bool")


def _request_id(value, field: str) -> str:
    if not isinstance(value, str) or not _REQUEST.match(value):
        raise WireError(field, f"{value!r} is not 8–64 lowercase hex digits")
    return value


def _validate_solve_reply(m):
    _field(m, "request", str, "the request id")
    _field(m, "worker", str, "the worker id")
    points = _array(m, "points", np.int64, (None,))
    k = points.shape[0]
    for name in ("P", "sigma"):
        _array(m, name, np.float64, (k, 2, 2))
    if m.get("A") is not None:
        _array(m, "A", np.float64, (k, 2, 2, 2, 2))
    for name in ("status", "iterations", "contacts", "n_particles"):
        _array(m, name, np.int64, (k,))
    _array(m, "fallbacks", np.bool_, (k,))
    for name in ("predicted", "path_springs"):
        if name in m:
            _array(m, name, np.bool_, (k,))
        else:  # a worker from before the field: nothing was predicted or switched
            m[name] = np.zeros(k, np.bool_)
    held = m.get("trial") is None
    if held != (m.get("trial_sha256") is None):
        raise WireError("trial", "trial and trial_sha256 must both be strings or both None")
    if not held:
        _field(m, "trial", str, "the trial-state file or None")
        _field(m, "trial_sha256", str, "its checksum or None")
    _field(m, "timing", dict, "a map of timings")


def _validate_persist(m):
    job_name(_field(m, "job", str, "the job's store folder"))
    requests = _field(m, "requests", list, "a list of request ids")
    if not 1 <= len(requests) <= MAX_POINTS:
        raise WireError("requests", f"{len(requests)} request ids; admissible 1..{MAX_POINTS}")
    for k, request in enumerate(requests):
        _request_id(request, f"requests[{k}]")


def _validate_persist_reply(m):
    _field(m, "worker", str, "the worker id")
    files = _field(m, "files", dict, "a map request -> [file, sha256]")
    for request, entry in files.items():
        _request_id(request, "files")
        if not (
            isinstance(entry, list) and len(entry) == 2 and all(isinstance(x, str) for x in entry)
        ):
            raise WireError(f"files[{request}]", "expected [file, sha256]")
    for k, request in enumerate(_field(m, "missing", list, "a list of request ids")):
        _request_id(request, f"missing[{k}]")


def _validate_error(m):
    if m.get("request") is not None:
        _field(m, "request", str, "the request id or None")
    _field(m, "worker", str, "the worker id")
    _field(m, "error", str, "the reason")
    _field(m, "retry", bool, "a bool")


def _validate_progress(m):
    job_name(_field(m, "job", str, "the job's id"))


_VALIDATORS = {
    "solve": _validate_solve,
    "solve_reply": _validate_solve_reply,
    "persist": _validate_persist,
    "persist_reply": _validate_persist_reply,
    "error": _validate_error,
    "progress": _validate_progress,
}
