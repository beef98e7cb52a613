"""Controller files: manifold controllers (Erez & Smart 2007, Sec. III) saved as ``.npz``.

A controller file is a NumPy ``.npz`` archive (never pickled, read with
``allow_pickle=False``) holding the arrays of :class:`ManifoldParams` -- ``centers``
(N, n), ``gains`` (N, n+1, m), ``scale`` (n,), ``sigma`` (), ``log_prior`` (N,) -- plus
``ring_id`` (N,) int, the ring each PE came from, and ``metadata``: a JSON document stored
as a uint8 byte array with

* ``schema_version``: int, currently 1;
* ``kind``: ``"ring"`` (one limit cycle) or ``"composite"`` (Sec. III-C.2);
* ``walker``: the walker's registry name, e.g. ``"compass"``, ``"rabbit"``;
* ``n_state``, ``n_control``: ``n`` and ``m``;
* ``rings``: one dict per ring with ``ring_id``, ``incline``, ``iteration``, ``n_pe`` and
  any extra keys of the caller's;
* ``info``: a free-form dict; a composite's ``ring_beta`` (a positive number, optional)
  makes it the ring-tempered composite (:mod:`~manifold_control.control.tempered`), 1 or
  absent eq. 3 itself (:func:`policy_of`).

:func:`save_controller` writes atomically; :func:`load_controller` validates everything and
raises :class:`ControllerFileError` with one line naming the file and the problem.
:func:`compose` stacks ring controllers into the paper's composite and
:func:`select_ring` masks a composite down to one of its rings.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np

from manifold_control.control.manifold import MASKED_LOG_PRIOR, ManifoldParams, make_params
from manifold_control.errors import InputError

#: the metadata schema this module writes and reads
SCHEMA_VERSION = 1
KINDS = ("ring", "composite")
_FLOAT_KEYS = ("centers", "gains", "scale", "sigma", "log_prior")
_KEYS = (*_FLOAT_KEYS, "ring_id", "metadata")
_RING_KEYS = ("ring_id", "incline", "iteration", "n_pe")


class ControllerFileError(InputError):
    """A controller file (or the controller about to be written) is invalid."""


@dataclass(frozen=True)
class ControllerFile:
    """A controller with its provenance, as stored in a controller file.

    Attributes:
        params: the policy (eqs. 1-3).
        ring_id: (N,) int64, the ring of each PE (a key of ``metadata["rings"]``).
        metadata: the JSON metadata (see the module docstring).
    """

    params: ManifoldParams
    ring_id: np.ndarray
    metadata: dict

    @property
    def walker(self) -> str:
        """The walker's registry name."""
        return self.metadata["walker"]

    @property
    def kind(self) -> str:
        """``"ring"`` or ``"composite"``."""
        return self.metadata["kind"]

    @property
    def rings(self) -> list[dict]:
        """Per-ring metadata."""
        return self.metadata["rings"]


def _json_default(obj: Any) -> Any:
    """Let NumPy scalars and arrays into the JSON metadata."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def _check_arrays(arrays: dict[str, np.ndarray]) -> str | None:
    """First problem with the arrays' dtypes, shapes and values, or None."""
    for key in _FLOAT_KEYS:
        if arrays[key].dtype.kind != "f":
            return f"{key} has dtype {arrays[key].dtype}, expected floating point"
    if arrays["ring_id"].dtype.kind not in "iu":
        return f"ring_id has dtype {arrays['ring_id'].dtype}, expected integer"
    c, g = arrays["centers"], arrays["gains"]
    if c.ndim != 2 or 0 in c.shape:
        return f"centers has shape {c.shape}, expected (N, n) with N, n >= 1"
    n_pe, n = c.shape
    if g.ndim != 3 or g.shape[1] != n + 1 or g.shape[2] < 1:
        return f"gains has shape {g.shape}, expected ({n_pe}, {n + 1}, m) for {n} states"
    if g.shape[0] != n_pe:
        return f"gains has shape {g.shape} but centers has {n_pe} rows"
    expected = {"scale": (n,), "sigma": (), "log_prior": (n_pe,), "ring_id": (n_pe,)}
    for key, shape in expected.items():
        if arrays[key].shape != shape:
            return f"{key} has shape {arrays[key].shape}, expected {shape}"
    for key in _FLOAT_KEYS:
        if not np.all(np.isfinite(arrays[key])):
            return f"{key} has non-finite entries (NaN or inf)"
    if not np.all(arrays["scale"] > 0):
        return "scale has entries <= 0"
    if not arrays["sigma"] > 0:
        return f"sigma is {float(arrays['sigma'])}, expected > 0"
    return None


def _check_metadata(meta: Any, arrays: dict[str, np.ndarray]) -> str | None:
    """First problem with the metadata (and its agreement with the arrays), or None."""
    if not isinstance(meta, dict):
        return f"metadata is a JSON {type(meta).__name__}, expected an object"
    for key in ("schema_version", "kind", "walker", "n_state", "n_control", "rings", "info"):
        if key not in meta:
            return f"metadata lacks {key!r}"
    version = meta["schema_version"]
    if type(version) is not int or version != SCHEMA_VERSION:
        return f"schema_version {version!r} is not supported (this reader knows {SCHEMA_VERSION})"
    if meta["kind"] not in KINDS:
        return f"kind {meta['kind']!r} is not one of {KINDS}"
    if not isinstance(meta["walker"], str) or not meta["walker"]:
        return f"walker {meta['walker']!r} is not a non-empty string"
    if not isinstance(meta["info"], dict):
        return "info is not a JSON object"
    beta = meta["info"].get("ring_beta", 1.0)
    if isinstance(beta, bool) or not isinstance(beta, (int, float)) or not (
            math.isfinite(beta) and beta > 0):
        return f"info.ring_beta {beta!r} is not a finite positive number"
    _, n = arrays["centers"].shape
    m = arrays["gains"].shape[2]
    if (meta["n_state"], meta["n_control"]) != (n, m):
        return (
            f"metadata says n_state={meta['n_state']!r}, n_control={meta['n_control']!r} "
            f"but the arrays have n={n}, m={m}"
        )
    rings = meta["rings"]
    if not isinstance(rings, list) or not rings:
        return "rings is not a non-empty list"
    for ring in rings:
        if not isinstance(ring, dict) or any(key not in ring for key in _RING_KEYS):
            return f"a ring entry lacks one of {_RING_KEYS}: {ring!r}"
    ids = [ring["ring_id"] for ring in rings]
    if any(type(i) is not int for i in ids) or len(set(ids)) != len(ids):
        return f"ring ids {ids} are not distinct integers"
    if meta["kind"] == "ring" and len(rings) != 1:
        return f"kind 'ring' needs exactly one ring, got {len(rings)}"
    values, counts = np.unique(arrays["ring_id"], return_counts=True)
    found = dict(zip(values.tolist(), counts.tolist(), strict=True))
    stray = sorted(set(found) - set(ids))
    if stray:
        return f"ring_id holds {stray} which the rings metadata does not list"
    for ring in rings:
        if ring["n_pe"] != found.get(ring["ring_id"], 0):
            return (
                f"ring {ring['ring_id']} says n_pe={ring['n_pe']!r} but ring_id has "
                f"{found.get(ring['ring_id'], 0)} PEs of it"
            )
    return None


def _arrays(params: ManifoldParams, ring_id: np.ndarray) -> dict[str, np.ndarray]:
    """The float64 arrays of a controller, keyed as in the file."""
    arrays = {key: np.asarray(getattr(params, key), dtype=np.float64) for key in _FLOAT_KEYS}
    arrays["ring_id"] = np.asarray(ring_id)
    return arrays


def write_npz_atomic(path: str | os.PathLike, arrays: dict[str, np.ndarray], *,
                     compressed: bool = True) -> None:
    """Write named arrays (no pickles) to ``path`` atomically: a temporary file in the
    same folder, flushed to disk, then renamed over ``path``, so ``path`` is either the
    old file or the complete new one; the temporary file is removed on any failure."""
    directory, name = os.path.split(os.path.abspath(os.fspath(path)))
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            (np.savez_compressed if compressed else np.savez)(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_controller(
    path: str | os.PathLike,
    params: ManifoldParams,
    *,
    walker: str,
    kind: str,
    rings: list[dict],
    ring_id: np.ndarray | None = None,
    info: dict | None = None,
) -> ControllerFile:
    """Validate a controller and write it atomically to ``path`` (exactly that name).

    The archive is written to a temporary file in the same directory, flushed to disk and
    renamed over ``path`` (``os.replace``), so ``path`` is either the old file or the
    complete new one; on failure the temporary file is removed.

    Args:
        path: destination (conventionally ``*.npz``).
        params: the policy.
        walker: walker registry name.
        kind: ``"ring"`` or ``"composite"``.
        rings: one dict per ring with ``ring_id``, ``incline``, ``iteration`` and extra
            JSON-able keys; ``n_pe`` is filled in from ``ring_id`` when absent.
        ring_id: (N,) int ring of each PE; ``None``: all PEs in ring ``rings[0]``.
        info: free-form JSON-able dict.

    Returns:
        What :func:`load_controller` will return for the file.
    """
    path = os.fspath(path)
    if ring_id is None:
        first = rings[0]["ring_id"] if rings and "ring_id" in rings[0] else 0
        ring_id = np.full(np.shape(params.centers)[0], first)
    ring_id = np.asarray(ring_id)
    if ring_id.dtype.kind in "iu":
        ring_id = ring_id.astype(np.int64)
    arrays = _arrays(params, ring_id)
    counts = dict(zip(*(a.tolist() for a in np.unique(ring_id, return_counts=True)), strict=True))
    rings = [
        {"n_pe": counts.get(r.get("ring_id"), 0), **r} if isinstance(r, dict) else r for r in rings
    ]
    meta = {
        "schema_version": SCHEMA_VERSION,
        "kind": kind,
        "walker": walker,
        "n_state": int(arrays["centers"].shape[-1]) if arrays["centers"].ndim == 2 else None,
        "n_control": int(arrays["gains"].shape[-1]) if arrays["gains"].ndim == 3 else None,
        "rings": rings,
        "info": {} if info is None else info,
    }
    try:
        text = json.dumps(meta, default=_json_default, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise ControllerFileError(f"controller file {path}: metadata is not JSON: {err}") from err
    meta = json.loads(text)
    problem = _check_arrays(arrays) or _check_metadata(meta, arrays)
    if problem:
        raise ControllerFileError(f"controller file {path}: {problem}")
    arrays["metadata"] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    write_npz_atomic(path, arrays)
    return ControllerFile(make_params(**{k: arrays[k] for k in _FLOAT_KEYS}), ring_id, meta)


def _read(path: str) -> dict[str, np.ndarray]:
    """Read every array of the archive without unpickling; one-line errors."""

    def fail(problem: str) -> ControllerFileError:
        return ControllerFileError(f"controller file {path}: {problem}")

    if not os.path.isfile(path):
        raise fail("no such file")
    if not zipfile.is_zipfile(path):
        raise fail("not a .npz (zip) archive; truncated or not a controller file")
    try:
        with np.load(path, allow_pickle=False) as archive:
            keys = list(archive.files)
            missing = [key for key in _KEYS if key not in keys]
            if missing:
                raise fail(f"missing arrays {missing}")
            extra = sorted(set(keys) - set(_KEYS))
            if extra:
                raise fail(f"unexpected arrays {extra}")
            arrays = {}
            for key in _KEYS:
                try:
                    arrays[key] = archive[key]
                except ValueError as err:
                    if "pickle" in str(err):
                        raise fail(f"{key} holds Python objects (a pickle); refused") from err
                    raise fail(f"{key} is unreadable: {err}") from err
    except ControllerFileError:
        raise
    except Exception as err:  # zipfile, zlib and format errors of damaged archives
        raise fail(f"damaged or truncated archive ({type(err).__name__}: {err})") from err
    return arrays


def policy_of(stored: ControllerFile, beta: float | None = None) -> tuple[Any, Any]:
    """``(policy, params)`` of a controller, ``u = policy(params, x)``: eq. 3
    (:func:`manifold.action`), or the ring-tempered composite (:func:`tempered.action`)
    of ring temperature ``beta`` (default: the file's ``info.ring_beta``, else 1) when
    that is not 1."""
    from manifold_control.control import manifold, tempered

    if beta is None:
        beta = float(stored.metadata["info"].get("ring_beta", 1.0))
    if beta == 1.0:
        return manifold.action, stored.params
    rings = np.unique(stored.ring_id, return_inverse=True)[1]  # 0 .. R-1
    return tempered.action, tempered.make(stored.params, rings, beta)


def load_controller(path: str | os.PathLike, *, walker: str | None = None) -> ControllerFile:
    """Read and validate a controller file.

    Args:
        path: the ``.npz`` file.
        walker: when given, the file's walker must be this one.

    Returns:
        The controller; every problem (missing, truncated, pickled, malformed, wrong
        version or walker) raises :class:`ControllerFileError` with one line.
    """
    path = os.fspath(path)
    arrays = _read(path)
    raw = arrays.pop("metadata")
    try:
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise ValueError(f"dtype {raw.dtype}, shape {raw.shape}")
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (ValueError, RecursionError) as err:
        raise ControllerFileError(
            f"controller file {path}: metadata is not UTF-8 JSON bytes ({err})"
        ) from err
    problem = _check_arrays(arrays) or _check_metadata(meta, arrays)
    if problem is None and walker is not None and meta["walker"] != walker:
        problem = f"is for walker {meta['walker']!r}, expected {walker!r}"
    if problem:
        raise ControllerFileError(f"controller file {path}: {problem}")
    params = make_params(**{key: arrays[key] for key in _FLOAT_KEYS})
    return ControllerFile(params, arrays["ring_id"].astype(np.int64), meta)


def compose(controllers: list[ControllerFile], *, sigma: float | None = None) -> ControllerFile:
    """The composite controller of Sec. III-C.2: the union of all PEs.

    Eqs. 1-3 make no assumption about the continuity of the centers, so the composite is
    used like any manifold controller. Rings are renumbered 0, 1, ... in the order given
    (each keeps its metadata, plus ``source_index``, ``source_ring_id`` and, from a ring
    file, its ``start_state``).

    Args:
        controllers: ring or composite controllers of one walker, with the same scale
            ``M`` and state/control sizes.
        sigma: the composite's bandwidth; ``None``: the components' common ``sigma``
            (which must then agree).

    Returns:
        A ``"composite"`` controller (not written anywhere).
    """
    if not controllers:
        raise ValueError("compose needs at least one controller")
    first = controllers[0]
    for c in controllers[1:]:
        if c.walker != first.walker:
            raise ValueError(f"cannot compose walkers {first.walker!r} and {c.walker!r}")
        if not np.array_equal(np.asarray(c.params.scale), np.asarray(first.params.scale)):
            raise ValueError(
                f"cannot compose controllers with different scales M: "
                f"{np.asarray(first.params.scale)} vs {np.asarray(c.params.scale)}"
            )
        if c.params.gains.shape[1:] != first.params.gains.shape[1:]:
            raise ValueError(
                f"cannot compose gains of shapes {first.params.gains.shape[1:]} and "
                f"{c.params.gains.shape[1:]} per PE"
            )
    sigmas = sorted({float(c.params.sigma) for c in controllers})
    if sigma is None:
        if len(sigmas) > 1:
            raise ValueError(f"components have different sigmas {sigmas}; pass sigma=")
        sigma = sigmas[0]
    rings, ring_ids = [], []
    for index, c in enumerate(controllers):
        renumber = {}
        # a ring file's start state is its ring's (a composite's rings carry their own)
        start = c.metadata["info"].get("start_state") if c.kind == "ring" else None
        for ring in c.rings:
            renumber[ring["ring_id"]] = len(rings)
            rings.append(
                {
                    **({"start_state": start} if start is not None else {}),
                    **ring,
                    "ring_id": len(rings),
                    "source_index": index,
                    "source_ring_id": ring["ring_id"],
                }
            )
        ring_ids.append(np.array([renumber[int(r)] for r in c.ring_id], dtype=np.int64))
    params = make_params(
        np.concatenate([np.asarray(c.params.centers) for c in controllers]),
        np.concatenate([np.asarray(c.params.gains) for c in controllers]),
        first.params.scale,
        sigma,
        np.concatenate([np.asarray(c.params.log_prior) for c in controllers]),
    )
    meta = {
        "schema_version": SCHEMA_VERSION,
        "kind": "composite",
        "walker": first.walker,
        "n_state": first.metadata["n_state"],
        "n_control": first.metadata["n_control"],
        "rings": rings,
        "info": {"components": [c.metadata["info"] for c in controllers]},
    }
    return ControllerFile(params, np.concatenate(ring_ids), meta)


def select_ring(params: ManifoldParams, ring_id: np.ndarray, which: int) -> ManifoldParams:
    """Mask every PE outside ring ``which`` via the log-prior.

    The masked PEs keep their place but get :data:`MASKED_LOG_PRIOR`, so eq. 3 sees only
    ring ``which`` (for choosing one ring per step, the paper's future work).

    Args:
        params: a composite's policy.
        ring_id: (N,) ring of each PE.
        which: the ring to keep.

    Returns:
        The masked policy (same shapes).
    """
    keep = np.asarray(ring_id) == which
    if not keep.any():
        raise ValueError(f"no PE belongs to ring {which}")
    log_prior = np.where(keep, np.asarray(params.log_prior), MASKED_LOG_PRIOR)
    return params._replace(log_prior=jnp.asarray(log_prior, dtype=jnp.float64))
