"""Argument checks shared by every entry point.

Each check runs on the host, before anything is traced or compiled, and raises a
`TypeError` (wrong kind of value) or a `ValueError` (right kind, wrong value) whose
message names the argument in backticks, shows the value given and says what to pass
instead. Values that only exist inside `jit` (a traced `t1`, say) pass through
unchanged; the caller checks them there with `eqx.error_if`.
"""

import math
import numbers
import operator
from typing import Any, Optional

import numpy as np


def is_traced(value: Any) -> bool:
    """Whether `value` (or any leaf of it) is a JAX tracer."""
    import jax

    return any(
        isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(value)
    )


def _named(name: str) -> str:
    """`name` in backticks, unless it already carries them (`"agent 2: `order`"`)."""
    return name if "`" in name else f"`{name}`"


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def integer(name: str, value: Any, *, minimum: Optional[int] = None) -> int:
    """`value` as a Python `int`, which must be at least `minimum`.

    Integers must be integers: `2.7` and `2.0` are refused (a float count is almost
    always a mistake), so are `True`/`False`; numpy integers and 0-d integer arrays
    are accepted.
    """
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{_named(name)} must be an integer, got the boolean {value!r}.")
    try:
        out = operator.index(value)
    except TypeError:
        hint = ""
        if isinstance(value, numbers.Real) and math.isfinite(float(value)):
            hint = (
                f" (pass {int(value)})"
                if float(value).is_integer()
                else " with no fractional part"
            )
        raise TypeError(
            f"{_named(name)} must be an integer, got {_show(value)} "
            f"({type(value).__name__}); pass an int{hint}."
        ) from None
    if minimum is not None and out < minimum:
        raise ValueError(f"{_named(name)} must be an integer >= {minimum}, got {out}.")
    return int(out)


def real(
    name: str,
    value: Any,
    *,
    minimum: Optional[float] = None,
    exclusive: bool = False,
    finite: bool = True,
) -> float:
    """`value` as a Python `float`: a real number, finite unless `finite=False`, and
    `>= minimum` (`> minimum` with `exclusive=True`)."""
    if isinstance(value, (bool, np.bool_)) or isinstance(value, (str, bytes)):
        raise TypeError(f"{_named(name)} must be a real number, got {_show(value)}.")
    try:
        array = np.asarray(value)
    except Exception:  # noqa: BLE001 - anything that is not array-like
        array = None
    if array is None or array.shape != () or array.dtype.kind not in "iuf":
        raise TypeError(
            f"{_named(name)} must be a real number, got {_show(value)} "
            f"({type(value).__name__})."
        )
    out = float(array)
    if math.isnan(out) or (finite and math.isinf(out)):
        raise ValueError(f"{_named(name)} must be a finite number, got {out}.")
    if minimum is not None:
        bad = out <= minimum if exclusive else out < minimum
        if bad:
            relation = ">" if exclusive else ">="
            raise ValueError(f"{_named(name)} must be {relation} {minimum:g}, got {out:g}.")
    return out


def positive(name: str, value: Any) -> float:
    """A finite number `> 0`."""
    return real(name, value, minimum=0.0, exclusive=True)


def optional_positive(name: str, value: Any) -> Optional[float]:
    """`None`, or a finite number `> 0` (a traced value passes through)."""
    if value is None or is_traced(value):
        return value
    return positive(name, value)


def boolean(name: str, value: Any) -> bool:
    """`True` or `False` (numpy booleans too), nothing else."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{_named(name)} must be True or False, got {_show(value)}.")
    return bool(value)


def choice(name: str, value: Any, choices: tuple) -> Any:
    """One of `choices`."""
    if not isinstance(value, str) or value not in choices:
        options = ", ".join(repr(c) for c in choices)
        raise ValueError(f"{_named(name)} must be one of {options}; got {_show(value)}.")
    return value


def tolerances(rtol: Any, atol: Any) -> tuple[float, float]:
    """Step-size controller tolerances: finite, non-negative, not both zero (traced
    values, inside a compiled program, pass through: they were checked before)."""
    if is_traced(rtol) or is_traced(atol):
        return rtol, atol
    rtol = real("rtol", rtol, minimum=0.0)
    atol = real("atol", atol, minimum=0.0)
    if rtol == 0 and atol == 0:
        raise ValueError(
            "`rtol` and `atol` are both 0: the error controller could never accept a "
            "step; pass e.g. `rtol=1e-6, atol=1e-8`."
        )
    return rtol, atol


def time_span(t0: Any, t1: Any) -> tuple[Any, Any]:
    """`(t0, t1)` with both finite and `t1 > t0`; traced values pass through."""
    if is_traced(t0) or is_traced(t1):
        for name, value in (("t0", t0), ("t1", t1)):
            if not is_traced(value):
                real(name, value)
        return t0, t1
    t0 = real("t0", t0)
    t1 = real("t1", t1)
    if not t1 > t0:
        raise ValueError(
            f"`t1` must be greater than `t0` = {t0:g}, got `t1` = {t1:g}; nejax "
            "integrates forward in time."
        )
    return t0, t1


def save_times(ts: Any, t0: Any, t1: Any) -> np.ndarray:
    """Explicit save times: a non-empty, finite, non-decreasing 1-d array in
    $[t_0, t_1]$ (the bounds are checked when they are concrete)."""
    array = np.asarray(ts, dtype=float)
    if array.ndim != 1 or array.shape[0] < 1:
        raise ValueError(
            f"`ts` must be a non-empty 1-d array of save times, got shape {array.shape}."
        )
    if not np.all(np.isfinite(array)):
        raise ValueError("`ts` holds NaN or inf; save times must be finite.")
    if np.any(np.diff(array) < 0):
        raise ValueError("`ts` must be sorted in increasing order.")
    if not (is_traced(t0) or is_traced(t1)):
        lo, hi = float(t0), float(t1)
        if array[0] < lo or array[-1] > hi:
            raise ValueError(
                f"`ts` must lie in [t0, t1] = [{lo:g}, {hi:g}], got values from "
                f"{array[0]:g} to {array[-1]:g}; widen [t0, t1] or drop those times."
            )
    return array


def solver(value: Any, *, name: str = "solver") -> Any:
    """`None` or a diffrax solver instance."""
    import diffrax

    if value is None or isinstance(value, diffrax.AbstractSolver):
        return value
    if isinstance(value, type) and issubclass(value, diffrax.AbstractSolver):
        raise TypeError(
            f"{_named(name)} must be a solver instance: pass `diffrax.{value.__name__}()`, "
            "not the class."
        )
    if isinstance(value, str):
        raise TypeError(
            f"{_named(name)} must be a diffrax solver instance such as `diffrax.Tsit5()`, "
            f"not the string {value!r}."
        )
    raise TypeError(
        f"{_named(name)} must be a diffrax solver instance such as `diffrax.Tsit5()`, got "
        f"{type(value).__name__}."
    )


def adjoint(value: Any) -> Any:
    """`None` or a diffrax adjoint instance."""
    import diffrax

    if value is None or isinstance(value, diffrax.AbstractAdjoint):
        return value
    raise TypeError(
        "`adjoint` must be a diffrax adjoint instance such as "
        f"`diffrax.RecursiveCheckpointAdjoint()`, got {_show(value)}."
    )


def finite_array(name: str, value: Any) -> np.ndarray:
    """`value` as a float numpy array with only finite entries."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as error:
        raise TypeError(
            f"{_named(name)} must be an array of real numbers, got {_show(value)} ({error})."
        ) from None
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{_named(name)} holds NaN or inf; it must be finite.")
    return array


def prng_key(name: str, key: Any):
    """The raw `(2,)` uint32 data of a PRNG key (new-style or legacy)."""
    import jax
    import jax.numpy as jnp

    if isinstance(key, numbers.Integral) and not isinstance(key, bool):
        raise TypeError(
            f"{_named(name)} must be a PRNG key, got the integer {key}; pass "
            f"`{name}=jax.random.key({key})`."
        )
    try:
        array = key if isinstance(key, jax.Array) else jnp.asarray(key)
    except (TypeError, ValueError):
        array = None
    if array is not None and jax.dtypes.issubdtype(array.dtype, jax.dtypes.prng_key):
        if array.shape != ():
            raise ValueError(
                f"{_named(name)} must be one PRNG key, got a batch of shape {array.shape}."
            )
        return jax.random.key_data(array)
    if array is None or array.shape != (2,) or array.dtype != jnp.uint32:
        raise TypeError(
            f"{_named(name)} must be a PRNG key (`jax.random.key(0)` or "
            f"`jax.random.PRNGKey(0)`), got {_show(key)}."
        )
    return array


def to_device(value: Any, dtype: Any = None):
    """`value` as a JAX array: `jax.device_put` of a numpy array when it is concrete
    (`jnp.asarray` of a host value compiles a small kernel per shape), `jnp.asarray`
    when it is traced."""
    import jax
    import jax.numpy as jnp

    if is_traced(value):
        return jnp.asarray(value, dtype)
    if isinstance(value, jax.Array) and (dtype is None or value.dtype == dtype):
        return value
    return jax.device_put(np.asarray(value, dtype))
