"""The option objects of `nejax._core.options`: `InitialConditions` merged with the keyword
forms, and a diffrax step-size controller turned into `(rtol, atol, adaptive)`."""

import diffrax
import numpy as np
import pytest

import nejax as nx
from nejax._core.options import initial_conditions, step_size_options


X0 = np.array([[1.0], [-1.0]])
W0 = np.array([[0.5], [0.25]])
STEP = dict(rtol=1e-8, atol=1e-9, adaptive=None, default_rtol=1e-8, default_atol=1e-9)


def test_initial_conditions_default_to_none():
    merged = initial_conditions(None, with_w=True)
    assert isinstance(merged, nx.InitialConditions)
    for field in ("x", "v", "xi", "estimates", "w", "law"):
        assert getattr(merged, field) is None


def test_the_object_and_the_keywords_merge_field_by_field():
    estimates = np.zeros((2, 2, 1))
    merged = initial_conditions(
        nx.InitialConditions(x=X0, xi="zero_estimate"),
        with_w=True, w0=W0, estimates0=estimates,
    )
    assert merged.x is X0 and merged.w is W0 and merged.estimates is estimates
    assert merged.xi == "zero_estimate"
    assert merged.v is None and merged.law is None
    # Keywords alone: the same object as the keywords in it.
    alone = initial_conditions(None, with_w=False, x0=X0, law0={"a": 1.0})
    assert alone.x is X0 and alone.law == {"a": 1.0} and alone.w is None


@pytest.mark.parametrize(
    "field, keyword", [("x", "x0"), ("v", "v0"), ("xi", "xi0"),
                       ("estimates", "estimates0"), ("w", "w0"), ("law", "law0")]
)
def test_a_value_given_twice_is_refused(field, keyword):
    with pytest.raises(
        ValueError,
        match=f"the initial {field} is given twice, as `{keyword}` and as `initial.{field}`",
    ):
        initial_conditions(
            nx.InitialConditions(**{field: X0}), with_w=True, **{keyword: X0}
        )


def test_initial_must_be_an_initial_conditions():
    with pytest.raises(TypeError, match="`initial` must be a `nejax.InitialConditions`, got dict"):
        initial_conditions({"x": X0}, with_w=True)
    with pytest.raises(TypeError, match="`initial` must be an instance, e.g. `nejax.InitialConditions\\(x=x0\\)`, not the class"):
        initial_conditions(nx.InitialConditions, with_w=True)


@pytest.mark.parametrize("form", ["object", "keyword"])
def test_w_is_refused_where_the_tool_draws_it(form):
    kw = dict(initial=nx.InitialConditions(w=W0)) if form == "object" else dict(w0=W0)
    with pytest.raises(ValueError, match="`initial.w` is not used here"):
        initial_conditions(kw.pop("initial", None), with_w=False, **kw)
    # Where one run starts from one w(0), both forms are taken.
    assert initial_conditions(
        nx.InitialConditions(w=W0) if form == "object" else None, with_w=True, **kw
    ).w is W0


def test_an_unknown_keyword_is_a_programming_error():
    with pytest.raises(AssertionError, match="unknown initial-condition keywords"):
        initial_conditions(None, with_w=True, y0=X0)


def test_no_controller_leaves_the_keyword_forms():
    assert step_size_options(None, **STEP) == (1e-8, 1e-9, None)
    assert step_size_options(None, **dict(STEP, rtol=1e-3, adaptive=False)) == (
        1e-3, 1e-9, False,
    )


def test_a_pid_controller_gives_its_tolerances_and_an_adaptive_step():
    controller = diffrax.PIDController(rtol=1e-4, atol=1e-6)
    assert step_size_options(controller, **STEP) == (1e-4, 1e-6, True)


def test_a_constant_step_is_a_fixed_step_with_the_keyword_tolerances():
    assert step_size_options(diffrax.ConstantStepSize(), **STEP) == (1e-8, 1e-9, False)


def test_a_controller_class_is_refused():
    with pytest.raises(TypeError, match="must be an instance.*not the class `PIDController`"):
        step_size_options(diffrax.PIDController, **STEP)


def test_another_controller_is_refused():
    with pytest.raises(
        TypeError,
        match="a `diffrax.PIDController` or a `diffrax.ConstantStepSize`, got StepTo",
    ):
        step_size_options(diffrax.StepTo(ts=np.linspace(0.0, 1.0, 5)), **STEP)


def test_adaptive_and_a_controller_are_refused_together():
    with pytest.raises(ValueError, match="`adaptive` and `stepsize_controller` both choose"):
        step_size_options(diffrax.ConstantStepSize(), **dict(STEP, adaptive=False))


@pytest.mark.parametrize("given", [dict(rtol=1e-3), dict(atol=1e-3)])
def test_tolerances_given_twice_are_refused(given):
    controller = diffrax.PIDController(rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="the tolerances are given twice"):
        step_size_options(controller, **dict(STEP, **given))


@pytest.mark.parametrize(
    "field, value",
    [("pcoeff", 0.3), ("icoeff", 0.5), ("dtmax", 0.1), ("safety", 0.8)],
)
def test_other_pid_fields_are_refused(field, value):
    controller = diffrax.PIDController(rtol=1e-4, atol=1e-6, **{field: value})
    with pytest.raises(ValueError, match=f"not its `{field}`.*leave those at their defaults"):
        step_size_options(controller, **STEP)


@pytest.mark.parametrize("field", ["jump_ts", "step_ts"])
def test_jump_and_step_times_are_refused(field):
    # diffrax builds a `ClipStepSizeController` around the PID controller for these.
    controller = diffrax.PIDController(rtol=1e-4, atol=1e-6, **{field: [0.5]})
    with pytest.raises(ValueError, match="not `jump_ts`/`step_ts` \\(nejax sets the jump times"):
        step_size_options(controller, **STEP)
