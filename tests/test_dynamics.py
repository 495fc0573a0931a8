"""The CasADi Lagrangian derivation against the paper's closed form and physics."""

import casadi as ca
import numpy as np
import paper
import pytest
import sympy as sp

from fracjoint.derive import derive_plant, rk4_step
from fracjoint.derive.layout import PLANT_BLOCKS


def _random_model(model, rng):
    """The paper model with every link parameter scaled randomly (lc kept inside l)."""
    l = rng.uniform(0.3, 1.2, model.n)
    return model.replace(l=l, lc=l * rng.uniform(0, 1, model.n), m=rng.uniform(0.1, 3, model.n),
                         I=rng.uniform(0.001, 0.1, model.n), gravity=rng.uniform(1, 20))


def _blocks(model):
    return {k: np.asarray(getattr(model, k)) for k in PLANT_BLOCKS}


def test_two_link_matches_paper_closed_form(paper_model, rng):
    plant = derive_plant(2)
    worst = 0.0
    for k in range(150):
        model = paper_model if k < 50 else _random_model(paper_model, rng)
        p, P = model.params(), _blocks(model)
        q, qd = rng.uniform(-np.pi, np.pi, 2), rng.uniform(-5, 5, 2)
        for got, want in [
            (plant.mass(q, p), paper.mass(q, P)),
            (plant.coriolis_force(q, qd, p), paper.coriolis_force(q, qd, P)),
            (plant.gravity(q, p), paper.gravity(q, P, model.gravity)),
        ]:
            got, want = np.asarray(got).reshape(want.shape), want
            worst = max(worst, np.max(np.abs(got - want)) / np.max(np.abs(want)))
    assert worst < 1e-12


@pytest.mark.parametrize("fixture", ["paper_model", "three_link_model"])
def test_mass_spd_and_skew_symmetry(fixture, rng, request):
    model = request.getfixturevalue(fixture)
    plant, p, n = derive_plant(model.n), model.params(), model.n
    h = 1e-6
    for _ in range(50):
        q, qd = rng.uniform(-np.pi, np.pi, n), rng.uniform(-3, 3, n)
        D = np.asarray(plant.mass(q, p))
        assert np.allclose(D, D.T, atol=0, rtol=1e-15)
        assert np.linalg.eigvalsh(D).min() > 0
        # D' along the motion q(t) = q + t qd by central differences (an independent route).
        mass = lambda q: np.asarray(plant.mass(q, p))  # noqa: E731
        Ddot = (mass(q + h * qd) - mass(q - h * qd)) / (2 * h)
        C = np.asarray(plant.coriolis(q, qd, p))
        N = Ddot - 2 * C
        assert np.max(np.abs(N + N.T)) < 1e-7 * max(1.0, np.max(np.abs(Ddot)))
        assert np.allclose(C @ qd, np.asarray(plant.coriolis_force(q, qd, p)).ravel())


def test_ode_is_the_papers_equations(paper_model, rng):
    plant, p, n = derive_plant(2), paper_model.params(), 2
    P = _blocks(paper_model)
    for _ in range(20):
        x, u, phi = rng.normal(size=5 * n), rng.normal(size=n), rng.normal(size=n)
        q, qd, th, thd, i = x.reshape(5, n)
        xdot = np.asarray(plant.ode(x, u, p, phi)).ravel().reshape(5, n)
        spring = P["K"] * (th - q)
        lhs = (paper.mass(q, P) @ xdot[1] + paper.coriolis_force(q, qd, P)
               + paper.gravity(q, P, 9.81))
        assert np.allclose(lhs, spring, rtol=1e-12, atol=1e-9)
        assert np.allclose(P["Jm"] * xdot[3] + P["Bm"] * thd + spring, P["km"] * i, rtol=1e-12)
        assert np.allclose(P["L"] * xdot[4] + P["R"] * i + P["kb"] * thd + phi, u, rtol=1e-12)
        assert np.array_equal(xdot[0], qd) and np.array_equal(xdot[2], thd)


@pytest.mark.parametrize("fixture", ["paper_model", "three_link_model"])
def test_energy_conserved_without_damping_or_current(fixture, request):
    """u = 0, Bm = 0, i = 0 (held: kb = 0 makes i' = 0), phi = 0: link + motor + spring energy."""
    model = request.getfixturevalue(fixture)
    n = model.n
    model = model.replace(Bm=np.zeros(n), kb=np.zeros(n))
    plant, p = derive_plant(n), model.params()
    x0 = np.concatenate([np.linspace(0.3, -0.4, n), np.linspace(1.0, -2.0, n),
                         np.linspace(0.35, -0.3, n), np.zeros(n), np.zeros(n)])
    at_rest = np.r_[x0[:n], np.zeros(n), x0[2 * n:]]
    assert float(plant.energy(x0, p) - plant.energy(at_rest, p)) > 0.1  # a real motion

    def drift(h):
        xs = np.asarray(rk4_step(plant.ode).mapaccum(round(2.0 / h))(x0, 0, p, 0, h))
        assert np.all(xs[4 * n:] == 0)
        E = np.asarray(plant.energy(np.column_stack([x0, xs]), p)).ravel()
        return np.max(np.abs(E - E[0])) / abs(E[0])

    coarse, fine = drift(1e-4), drift(5e-5)
    assert fine < 1e-6
    assert coarse / fine > 16  # the drift left is RK4 truncation (order >= 4), not the model


def test_three_link_mass_matches_sympy_lagrangian(three_link_model, rng):
    """An independent SymPy derivation: D = sum m Jv^T Jv + I Jw^T Jw from the COM positions."""
    n = 3
    q = sp.symbols("q1:4")
    l, lc, m, I = (sp.symbols(f"{k}1:4") for k in ("l", "lc", "m", "I"))
    T = 0
    qd = sp.symbols("dq1:4")
    for j in range(n):
        a = [sum(q[: k + 1]) for k in range(n)]
        x = sum(l[k] * sp.cos(a[k]) for k in range(j)) + lc[j] * sp.cos(a[j])
        y = sum(l[k] * sp.sin(a[k]) for k in range(j)) + lc[j] * sp.sin(a[j])
        vx = sum(sp.diff(x, q[k]) * qd[k] for k in range(n))
        vy = sum(sp.diff(y, q[k]) * qd[k] for k in range(n))
        T += m[j] * (vx**2 + vy**2) / 2 + I[j] * sum(qd[: j + 1]) ** 2 / 2
    D = sp.hessian(T, qd)
    f = sp.lambdify([q, l, lc, m, I], D, "numpy")
    plant, p = derive_plant(n), three_link_model.params()
    M = three_link_model
    for _ in range(30):
        qv = rng.uniform(-np.pi, np.pi, n)
        want = np.array(f(qv, M.l, M.lc, M.m, M.I), dtype=float)
        assert np.allclose(np.asarray(plant.mass(qv, p)), want, rtol=1e-12, atol=0)


def test_ode_uses_a_compact_expression_graph():
    """CSE and a mass-matrix solve keep the graph small (no symbolic inverse blow-up)."""
    sizes = {n: derive_plant(n).ode.n_instructions() for n in (2, 3, 4)}
    assert sizes[4] < 4 * sizes[3] < 16 * sizes[2]
    assert isinstance(derive_plant(2).ode, ca.Function)
