"""Inverse kinematics and the circle reference: FK(IK(x)) = x, exact derivatives."""

import numpy as np
import pytest

from fracjoint.derive import InputError, derive_plant
from fracjoint.derive.kinematics import Circle, circle_reference, numerical_ik

T = np.linspace(0.0, 10.0, 201)


@pytest.mark.parametrize("fixture", ["paper_model", "three_link_model"])
def test_fk_of_ik_is_the_circle(fixture, request):
    model = request.getfixturevalue(fixture)
    circle = Circle()
    ref = circle_reference(model, circle, T)
    a = 2 * np.pi * T / circle.period
    want = np.column_stack([0.8 + 0.2 * np.cos(a), 1.0 + 0.2 * np.sin(a)])
    fk = derive_plant(model.n).fk
    got = np.asarray(fk(ref.q.T, model.params())).T
    assert np.max(np.abs(got - want)) < 1e-12
    assert np.allclose(ref.x, want, atol=1e-15)
    assert ref.x[0] == pytest.approx([1.0, 1.0])  # starts at angle 0


@pytest.mark.parametrize("fixture", ["paper_model", "three_link_model"])
def test_reference_derivatives_are_exact(fixture, request):
    """Against the task-space rates (J q' = x') and central differences of the samples."""
    model = request.getfixturevalue(fixture)
    ref = circle_reference(model, Circle(), T)
    w = 2 * np.pi / 10.0
    a = w * T
    xdot = np.column_stack([-0.2 * w * np.sin(a), 0.2 * w * np.cos(a)])
    J = derive_plant(model.n).jacobian
    for k in range(0, T.size, 20):
        assert np.allclose(np.asarray(J(ref.q[k], model.params())) @ ref.qd[k], xdot[k],
                           rtol=0, atol=1e-12)
    h = 1e-5
    t = T[1:-1:25]
    plus, minus = circle_reference(model, Circle(), t + h), circle_reference(model, Circle(), t - h)
    mid = circle_reference(model, Circle(), t)
    assert np.allclose((plus.q - minus.q) / (2 * h), mid.qd, rtol=0, atol=1e-8)
    assert np.allclose((plus.qd - minus.qd) / (2 * h), mid.qdd, rtol=0, atol=1e-7)


def test_two_link_branch_and_numerical_ik_agree(paper_model):
    ref = circle_reference(paper_model, Circle(), T)
    assert np.all(ref.q[:, 1] > 0)  # default elbow branch q2 > 0
    down = circle_reference(paper_model, Circle(), T, elbow=-1)
    assert np.all(down.q[:, 1] < 0)
    fk = derive_plant(2).fk
    assert np.allclose(np.asarray(fk(down.q.T, paper_model.params())).T, ref.x, atol=1e-12)
    for k in range(0, T.size, 40):
        q = numerical_ik(paper_model, ref.x[k], q_guess=ref.q[k] + 0.05)
        assert np.allclose(q, ref.q[k], atol=1e-11)


def test_angles_are_unwrapped(paper_model):
    """A circle around the base makes q1 run through +-pi: the reference must stay continuous."""
    ref = circle_reference(paper_model, Circle(center=(0.0, 0.0), radius=1.0), T)
    assert np.max(np.abs(np.diff(ref.q, axis=0))) < 0.1
    assert ref.q[-1, 0] - ref.q[0, 0] == pytest.approx(2 * np.pi, abs=1e-9)


@pytest.mark.parametrize("circle", [Circle(center=(1.4, 0.0), radius=0.2),
                                    Circle(center=(0.0, 0.0), radius=1.6)])
def test_unreachable_circle_is_an_input_error(paper_model, circle):
    with pytest.raises(InputError, match="workspace"):
        circle_reference(paper_model, circle, T)
    with pytest.raises(InputError, match="workspace"):
        numerical_ik(paper_model, [2.0, 0.0])
