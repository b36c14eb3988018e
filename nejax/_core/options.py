"""Options as objects, the way diffrax users pass them.

Two groups of keyword arguments recur in every driver (`nejax.simulate`,
`nejax.montecarlo`, `nejax.tune`, `nejax.worst_case`):

- the initial conditions `x0`, `v0`, `xi0`, `estimates0`, `w0`, `law0`, which
  `initial=nejax.InitialConditions(...)` gives as one state;
- the step-size control `rtol`, `atol` and the choice of a fixed step, which
  `stepsize_controller=` gives as a diffrax controller (`diffrax.PIDController(rtol=...,
  atol=...)` or `diffrax.ConstantStepSize()`).

The keyword forms keep working; giving a value both ways is an error that names both.
"""

from typing import Any, Optional

import equinox as eqx


class InitialConditions(eqx.Module):
    """The initial state of a closed loop, as one object.

    **Arguments (all optional, zero by default):**

    - `x`: the actions $x(0)$, shape `(N, n_i)` (the keyword form `x0`).
    - `v`: the higher integrator states, shape `(N, r_max - 1, n_i)` (`v0`).
    - `xi`: the observer states $\\xi(0)$, or `"zero_estimate"` (`xi0`).
    - `estimates`: the agents' estimates of the others' actions (`estimates0`).
    - `w`: the exosystems' $w(0)$, shape `(N, q)` (`w0`); only where one run starts
      from one $w(0)$ (`simulate`): the ensembles draw it from their set.
    - `law`: the initial conditions of a law other than the paper's (`law0`).

    `nejax.simulate(game, agents, t1=5.0, initial=nx.InitialConditions(x=x0, w=w0))`
    is `nejax.simulate(game, agents, t1=5.0, x0=x0, w0=w0)`.
    """

    x: Any = None
    v: Any = None
    xi: Any = None
    estimates: Any = None
    w: Any = None
    law: Any = None


_KEYWORDS = {
    "x": "x0", "v": "v0", "xi": "xi0", "estimates": "estimates0", "w": "w0", "law": "law0"
}


def initial_conditions(
    initial: Optional[InitialConditions], *, with_w: bool, **keywords: Any
) -> InitialConditions:
    """Merge `initial` with the keyword forms (`x0=...`, ...) into one
    `InitialConditions`; a value given both ways, or a `w` where the tool draws
    $w(0)$ itself (`with_w=False`), is a `ValueError`."""
    if initial is InitialConditions:
        raise TypeError(
            "`initial` must be an instance, e.g. `nejax.InitialConditions(x=x0)`, not "
            "the class `nejax.InitialConditions`."
        )
    if initial is not None and not isinstance(initial, InitialConditions):
        raise TypeError(
            "`initial` must be a `nejax.InitialConditions`, got "
            f"{type(initial).__name__}; e.g. `initial=nejax.InitialConditions(x=x0)`."
        )
    unknown = set(keywords) - set(_KEYWORDS.values())
    if unknown:  # a programming error in nejax, not a user's
        raise AssertionError(f"unknown initial-condition keywords {sorted(unknown)}")
    initial = InitialConditions() if initial is None else initial
    values = {}
    for field, keyword in _KEYWORDS.items():
        mine, theirs = getattr(initial, field), keywords.get(keyword)
        if mine is not None and theirs is not None:
            raise ValueError(
                f"the initial {field} is given twice, as `{keyword}` and as "
                f"`initial.{field}`; give it one way."
            )
        values[field] = theirs if mine is None else mine
    if not with_w and values["w"] is not None:
        raise ValueError(
            "`initial.w` is not used here: this tool draws $w(0)$ from its set `W`; "
            "leave `w` out (or use `nejax.simulate` for one $w(0)$)."
        )
    return InitialConditions(**values)


def step_size_options(
    stepsize_controller: Any,
    *,
    rtol: Any,
    atol: Any,
    adaptive: Optional[bool],
    default_rtol: float,
    default_atol: float,
) -> tuple[Any, Any, Optional[bool]]:
    """`(rtol, atol, adaptive)` from a diffrax step-size controller and the keyword
    forms. `diffrax.PIDController(rtol=..., atol=...)` gives the tolerances and an
    adaptive step, `diffrax.ConstantStepSize()` a fixed step (`dt0`); `None` leaves the
    keyword forms as they are."""
    import diffrax

    if stepsize_controller is None:
        return rtol, atol, adaptive
    if isinstance(stepsize_controller, type):
        raise TypeError(
            "`stepsize_controller` must be an instance, e.g. "
            "`diffrax.PIDController(rtol=1e-6, atol=1e-8)`, not the class "
            f"`{stepsize_controller.__name__}`."
        )
    if adaptive is not None:
        raise ValueError(
            "`adaptive` and `stepsize_controller` both choose the step; give one "
            "(`diffrax.ConstantStepSize()` is `adaptive=False`)."
        )
    if isinstance(stepsize_controller, diffrax.ConstantStepSize):
        return rtol, atol, False
    if isinstance(stepsize_controller, diffrax.ClipStepSizeController):
        # What `diffrax.PIDController(..., jump_ts=...)` (or `step_ts`) builds.
        raise ValueError(
            "`stepsize_controller`: nejax takes the tolerances (`rtol`, `atol`) of a "
            "`diffrax.PIDController`, not `jump_ts`/`step_ts` (nejax sets the jump "
            "times of switching graphs itself); leave those out."
        )
    if not isinstance(stepsize_controller, diffrax.PIDController):
        raise TypeError(
            "`stepsize_controller` must be a `diffrax.PIDController` or a "
            f"`diffrax.ConstantStepSize`, got {type(stepsize_controller).__name__}."
        )
    if rtol != default_rtol or atol != default_atol:
        raise ValueError(
            "the tolerances are given twice, as `rtol`/`atol` and in "
            "`stepsize_controller`; give them one way."
        )
    plain = diffrax.PIDController(
        rtol=stepsize_controller.rtol, atol=stepsize_controller.atol
    )
    changed = [
        name
        for name in ("pcoeff", "icoeff", "dcoeff", "dtmin", "dtmax", "force_dtmin",
                     "factormin", "factormax", "safety", "error_order", "norm")
        if hasattr(plain, name)
        and not _same(getattr(stepsize_controller, name), getattr(plain, name))
    ]
    if changed:
        raise ValueError(
            "`stepsize_controller`: nejax takes the tolerances (`rtol`, `atol`) of a "
            f"`diffrax.PIDController`, not its {', '.join(f'`{n}`' for n in changed)}; "
            "leave those at their defaults."
        )
    return stepsize_controller.rtol, stepsize_controller.atol, True


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(a is b or a == b)
    except Exception:  # arrays compare elementwise
        return False
