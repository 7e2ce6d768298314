"""Argument checks shared by every sub-package.

Each check raises ``ValueError`` naming the argument and what was wrong with it.
With ``ivadjax/_types.py`` (which imports nothing from ivadjax) this module forms
the bottom of the package's import graph: it imports only ``_types``. Value checks
(finiteness, ranges) run only on concrete arrays: inside ``jax.jit`` or ``jax.vmap``
the values are tracers, and only the shape checks apply there.
"""

from __future__ import annotations

import contextlib
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._types import Episodes

__all__ = [
    "is_concrete",
    "as_float_array",
    "check_array",
    "check_rank",
    "check_finite",
    "all_finite",
    "value_range",
    "check_positive_int",
    "check_int",
    "check_range",
    "check_choice",
    "check_dims",
    "check_key",
    "check_episodes",
    "check_file",
]

try:  # the public location on the jax versions this runs on; the private one on newer ones
    _Tracer = jax.core.Tracer
except AttributeError:  # pragma: no cover
    from jax._src.core import Tracer as _Tracer


def is_concrete(*xs) -> bool:
    """True if none of ``xs`` is a tracer (i.e. the call is not inside jit/vmap/grad)."""
    return not any(isinstance(x, _Tracer) for x in xs)


def as_float_array(name: str, x, *, rank: int | None = None, finite: bool = True) -> jax.Array:
    """Converts ``x`` to a floating jax array (at least float32) and checks it.

    Args:
        name: the argument's name, used in error messages.
        x: array-like.
        rank: required number of dimensions, if given.
        finite: if True, NaN or inf values raise (concrete inputs only).

    Returns:
        ``x`` as a jax array of dtype float32 (float64 if ``x`` is float64 and
        64-bit mode is enabled).
    """
    if x is None:
        raise ValueError(f"{name} must be an array, got None")
    if is_concrete(x) and not isinstance(x, (jax.Array, np.ndarray)):
        try:
            x = np.asarray(x)
        except Exception as err:  # ragged lists and the like
            raise ValueError(f"{name} must be array-like: {err}") from None
        if x.dtype == object:
            raise ValueError(f"{name} must be a numeric array, got dtype object")
    dtype = x.dtype
    if not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)
            or dtype == bool):
        raise ValueError(f"{name} must be numeric, got dtype {dtype}")
    target = jnp.promote_types(dtype, jnp.float32) if jnp.issubdtype(dtype, jnp.floating) \
        else jnp.float32
    concrete = is_concrete(x)
    # Eagerly for a concrete input: under a caller's jit, jnp.asarray of a numpy array
    # it closes over would be staged into the trace (a tracer), and every value check
    # after this one would be skipped.
    with jax.ensure_compile_time_eval() if concrete else contextlib.nullcontext():
        x = jnp.asarray(x, dtype=jax.dtypes.canonicalize_dtype(target))
    if rank is not None:
        check_rank(name, x, rank)
    if finite:
        check_finite(name, x)
    return x


def check_rank(name: str, x, rank: int, dims: str | None = None) -> None:
    """Raises unless ``x.ndim == rank``; ``dims`` names the axes, e.g. ``"[N, C]"``."""
    ndim = getattr(x, "ndim", None)
    if ndim != rank:
        want = f"a {rank}-D array {dims}" if dims else f"{rank} dimensions"
        raise ValueError(f"{name} must have {want}, got shape {getattr(x, 'shape', None)}")


def check_array(name: str, x, *, rank: int | None = None, dims: str | None = None,
                floating: bool = False, finite: bool = False):
    """Checks an array argument without converting or copying it.

    Args:
        name: the argument's name, used in error messages.
        x: the value; anything with ``ndim``, ``shape`` and ``dtype`` (numpy,
            jax, tracers).
        rank: required number of dimensions, if given.
        dims: names of the axes for the message, e.g. ``"[Q, C]"``.
        floating: require a floating dtype.
        finite: require finite values (concrete inputs only).

    Returns:
        ``x`` unchanged.
    """
    if not all(hasattr(x, a) for a in ("ndim", "shape", "dtype")):
        raise ValueError(f"{name} must be an array, got {type(x).__name__}")
    if rank is not None:
        check_rank(name, x, rank, dims)
    if floating and not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name} must be floating point, got dtype {x.dtype}")
    if finite:
        check_finite(name, x)
    return x


@jax.jit
def _all_finite(x) -> jax.Array:
    # one compiled program per shape, not one per operation
    return jnp.all(jnp.isfinite(x))


def all_finite(*xs) -> bool:
    """True if every (concrete) array in ``xs`` is free of NaN and inf.

    Reduced where each array lives, one compiled program per shape, and eagerly even
    when the caller traces a function that closes over them (a scalar comes to the
    host per array). Integer arrays are finite.
    """
    with jax.ensure_compile_time_eval():
        return all(not jnp.issubdtype(jnp.result_type(x), jnp.inexact)
                   or bool(_all_finite(jnp.asarray(x))) for x in xs)


def value_range(x, axis=None) -> tuple:
    """``(min, max)`` of a concrete array as numpy values, reduced where it lives and
    eagerly even inside a caller's trace (only the two results come to the host)."""
    with jax.ensure_compile_time_eval():
        return np.asarray(jnp.min(x, axis=axis)), np.asarray(jnp.max(x, axis=axis))


def check_finite(name: str, x) -> None:
    """Raises if a concrete ``x`` holds NaN or inf (no-op on tracers).

    A jax array is reduced where it lives (one scalar comes to the host); the
    offending index is located only when the check fails.
    """
    if not is_concrete(x):
        return
    if isinstance(x, jax.Array) and all_finite(x):
        return
    bad = ~np.isfinite(np.asarray(x))
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name} must be finite, found {int(bad.sum())} NaN/inf value(s), "
            f"first at index {where}")


def check_file(what: str, path) -> str:
    """Returns ``os.fspath(path)``; raises unless it names an existing file (not a folder).

    ``what`` describes the file in the message (e.g. ``"weights file"``).
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise ValueError(f"{what} {path!r} is a folder, not a file")
    if not os.path.isfile(path):
        raise ValueError(f"{what} {path!r} does not exist")
    return path


def check_positive_int(name: str, value, *, minimum: int = 1) -> int:
    """Returns ``int(value)``; raises unless it is an integer ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return check_int(name, value, minimum=minimum)


def check_int(name: str, value, *, minimum: int | None = None,
              maximum: int | None = None) -> int:
    """Returns ``int(value)``; raises unless it is an integer in ``[minimum, maximum]``.

    Python and numpy integers are accepted; booleans and floats are not.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {value}")
    return value


def check_range(name: str, value, *, low: float | None = None, high: float | None = None,
                low_open: bool = False, high_open: bool = False) -> float:
    """Returns ``float(value)``; raises unless it is a finite real number in the range.

    Args:
        name: the argument's name.
        value: a Python or numpy real number (or a 0-d array).
        low, high: bounds (``None``: unbounded on that side).
        low_open, high_open: exclude the bound itself.
    """
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    lo_ok = low is None or (v > low if low_open else v >= low)
    hi_ok = high is None or (v < high if high_open else v <= high)
    if not (lo_ok and hi_ok):
        lb = "(" if low_open else "["
        rb = ")" if high_open else "]"
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        raise ValueError(f"{name} must be in {lb}{lo}, {hi}{rb}, got {value!r}")
    return v


def check_key(name: str, key):
    """Raises unless ``key`` is a single jax PRNG key.

    Accepts a typed key (``jax.random.key``) of shape ``()`` or a raw
    ``uint32[2]`` key (``jax.random.PRNGKey``); returns it unchanged.
    """
    dtype = getattr(key, "dtype", None)
    if dtype is None:
        raise ValueError(f"{name} must be a jax PRNG key (jax.random.key(seed)), got {key!r}")
    if jnp.issubdtype(dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"{name} must be a single PRNG key, got a key array of shape {key.shape}")
        return key
    if dtype == jnp.uint32 and tuple(key.shape) == (2,):
        return key
    raise ValueError(
        f"{name} must be a jax PRNG key (jax.random.key(seed)), got an array of dtype {dtype} "
        f"and shape {tuple(key.shape)}")


def check_episodes(episodes, *, name: str = "episodes", features: Sequence[str] = (),
                   frames: bool = False, fields: Sequence[str] = ()):
    """Checks an :class:`ivadjax._types.Episodes` argument.

    Args:
        episodes: the value to check.
        name: the argument's name.
        features: feature names that must be among ``episodes.feature_names``.
        frames: require camera frames (``frames`` and ``frame_index``).
        fields: further optional fields that must be present (e.g. ``"onset"``,
            ``"segmentation"``).

    Returns:
        ``episodes`` unchanged.
    """
    if not isinstance(episodes, Episodes):
        raise ValueError(f"{name} must be ivadjax Episodes, got {type(episodes).__name__}")
    f = episodes.features
    check_rank(f"{name}.features", f, 3, "[B, T, F]")
    b, t, nf = f.shape
    if len(episodes.feature_names) != nf:
        raise ValueError(f"{name}.feature_names has {len(episodes.feature_names)} names for "
                         f"{nf} feature columns")
    for field in ("phase", "skill", "label"):
        arr = getattr(episodes, field)
        if tuple(arr.shape) != (b, t):
            raise ValueError(f"{name}.{field} must have shape [B, T] = {(b, t)}, "
                             f"got {tuple(arr.shape)}")
    if tuple(episodes.anomaly.shape) != (b,):
        raise ValueError(f"{name}.anomaly must have shape [B] = {(b,)}, "
                         f"got {tuple(episodes.anomaly.shape)}")
    missing = [n for n in features if n not in episodes.feature_names]
    if missing:
        raise ValueError(f"{name} lacks feature(s) {missing}; it has {list(episodes.feature_names)}")
    if frames:
        if episodes.frames is None or episodes.frame_index is None:
            raise ValueError(f"{name} has no camera frames (frames / frame_index are None)")
        fr = episodes.frames
        if fr.ndim != 5 or fr.shape[0] != b or fr.shape[-1] != 3:
            raise ValueError(f"{name}.frames must have shape [B, Tf, H, W, 3] with B = {b}, "
                             f"got {tuple(fr.shape)}")
        if tuple(episodes.frame_index.shape) != (fr.shape[1],):
            raise ValueError(f"{name}.frame_index must have shape [Tf] = {(fr.shape[1],)}, "
                             f"got {tuple(episodes.frame_index.shape)}")
    absent = [fl for fl in fields if getattr(episodes, fl, None) is None]
    if absent:
        raise ValueError(f"{name} lacks field(s) {absent}")
    return episodes


def check_choice(name: str, value, choices: Sequence[str]) -> str:
    """Raises unless ``value`` is one of ``choices`` (listing them)."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value


def check_dims(name: str, dims, size: int) -> tuple[int, ...]:
    """Checks a sequence of distinct dimension indices in ``[0, size)``."""
    try:
        dims = tuple(int(d) for d in dims)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of integers, got {dims!r}") from None
    if not dims:
        raise ValueError(f"{name} must not be empty")
    if len(set(dims)) != len(dims):
        raise ValueError(f"{name} has repeated indices: {list(dims)}")
    bad = [d for d in dims if not 0 <= d < size]
    if bad:
        raise ValueError(f"{name} indices {bad} are out of range for {size} dimensions")
    return dims
