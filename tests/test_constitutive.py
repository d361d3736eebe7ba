"""Physics checks of the constitutive laws (SPEC 3): reference state, objectivity, point responses against
independent numpy implementations, scaling, the active-stress switch and tangent consistency.

The UFL stresses are evaluated at a homogeneous deformation by compiling them as ``dolfinx.fem.Expression``
with F and the fibre frame as ``Constant`` s on a one-cell mesh (the real form-compiler pipeline).
"""

from __future__ import annotations

import heartpatch  # noqa: F401  (MPI before dolfinx)

import dataclasses

import dolfinx
import dolfinx.fem
import numpy as np
import pytest
import ufl
from mpi4py import MPI

from heartpatch import constitutive as cm

RNG = np.random.default_rng(20210415)
QUAD = {"quadrature_degree": 4}
I3 = np.eye(3)


# ----------------------------------------------------------------------------------------------------------------
# Evaluating a UFL stress at a homogeneous deformation
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cell():
    return dolfinx.mesh.create_unit_cube(MPI.COMM_SELF, 1, 1, 1)


class PointStress:
    """S(F, e_f, e_s, e_n) of a law compiled once, evaluated for any constant F and fibre frame."""

    def __init__(self, mesh, build):
        self.mesh = mesh
        self.F = dolfinx.fem.Constant(mesh, np.eye(3))
        self.frame = [dolfinx.fem.Constant(mesh, np.eye(3)[i]) for i in range(3)]
        expr = build(self.F, *self.frame)
        self.shape = expr.ufl_shape
        self.expr = dolfinx.fem.Expression(expr, np.array([[0.25, 0.25, 0.25]]))

    def __call__(self, F, frame=I3):
        self.F.value[:] = F
        for const, vec in zip(self.frame, frame):
            const.value[:] = vec
        values = self.expr.eval(self.mesh, np.array([0], dtype=np.int32))
        return values.reshape(self.shape)


def random_frame():
    """A random right-handed orthonormal frame (rows e_f, e_s, e_n)."""
    Q, _ = np.linalg.qr(RNG.normal(size=(3, 3)))
    return Q.T * np.sign(np.linalg.det(Q))


def random_rotation():
    Q, R = np.linalg.qr(RNG.normal(size=(3, 3)))
    Q = Q @ np.diag(np.sign(np.diag(R)))
    return Q if np.linalg.det(Q) > 0 else -Q


def random_F(scale=0.15):
    while True:
        F = I3 + scale * RNG.normal(size=(3, 3))
        if np.linalg.det(F) > 0.5:
            return F


# ----------------------------------------------------------------------------------------------------------------
# Independent numpy implementations of the formulas (SPEC 3 and the laws' defining energies)
# ----------------------------------------------------------------------------------------------------------------
def sym_outer(a, b):
    return 0.5 * (np.outer(a, b) + np.outer(b, a))


def np_paper(F, frame, p: cm.Nordsletten2021):
    f, s, n = frame
    C = F.T @ F
    J = np.linalg.det(F)
    Ci = np.linalg.inv(C)
    I = {
        k: np.tensordot(C, sym_outer(a, b))
        for k, (a, b) in {"ff": (f, f), "ss": (s, s), "nn": (n, n), "fs": (f, s), "fn": (f, n), "sn": (s, n)}.items()
    }
    W1 = np.exp(p.b1 * (np.trace(C) - 3))
    W2 = np.exp(p.b2 * (I["fs"] ** 2 + I["fn"] ** 2 + I["sn"] ** 2))
    S_v = (
        p.b_ff * (W1 * I["ff"] - 1) * np.outer(f, f)
        + p.b_ss * (W1 * I["ss"] - 1) * np.outer(s, s)
        + p.b_nn * (W1 * I["nn"] - 1) * np.outer(n, n)
        + W2
        * (p.b_fs * I["fs"] * sym_outer(f, s) + p.b_fn * I["fn"] * sym_outer(f, n) + p.b_sn * I["sn"] * sym_outer(s, n))
    )
    S_e = p.a * J ** (-2 / 3) * (I3 - np.trace(C) / 3 * Ci)
    S_p = Ci * (p.K1 * (J - 1) * J + p.K2 * np.log(J))
    return S_v, S_e, S_p


def np_active(F, f, alpha):
    lam = np.sqrt(f @ F.T @ F @ f)
    if lam <= 0.8:
        return np.zeros((3, 3))
    return alpha * np.tanh(3.75 * (lam - 0.8)) ** 2 * (np.outer(f, f) + I3 / 3)


def np_volumetric(F, kappa):
    J = np.linalg.det(F)
    return 0.5 * kappa * (J**2 - 1) * np.linalg.inv(F.T @ F)


def np_guccione(F, frame, p: cm.Guccione):
    f, s, n = frame
    E = 0.5 * (F.T @ F - I3)
    Eab = lambda a, b: a @ E @ b  # noqa: E731
    Q = (
        p.b_f * Eab(f, f) ** 2
        + p.b_t * (Eab(s, s) ** 2 + Eab(n, n) ** 2 + 2 * Eab(s, n) ** 2)
        + p.b_fs * (2 * Eab(f, s) ** 2 + 2 * Eab(f, n) ** 2)
    )
    dQ = (
        2 * p.b_f * Eab(f, f) * np.outer(f, f)
        + p.b_t * (2 * Eab(s, s) * np.outer(s, s) + 2 * Eab(n, n) * np.outer(n, n) + 4 * Eab(s, n) * sym_outer(s, n))
        + p.b_fs * (4 * Eab(f, s) * sym_outer(f, s) + 4 * Eab(f, n) * sym_outer(f, n))
    )
    return 0.5 * p.C * np.exp(Q) * dQ + np_volumetric(F, p.kappa)


def np_holzapfel_ogden(F, frame, p: cm.HolzapfelOgden):
    f, s, _ = frame
    C = F.T @ F
    J = np.linalg.det(F)
    Ci = np.linalg.inv(C)
    I1b = J ** (-2 / 3) * np.trace(C)
    S = p.a * np.exp(p.b * (I1b - 3)) * J ** (-2 / 3) * (I3 - np.trace(C) / 3 * Ci)
    for a_i, b_i, e in ((p.a_f, p.b_f, f), (p.a_s, p.b_s, s)):
        I4 = e @ C @ e
        if I4 > 1:
            S = S + 2 * a_i * (I4 - 1) * np.exp(b_i * (I4 - 1) ** 2) * np.outer(e, e)
    I8 = f @ C @ s
    S = S + 2 * p.a_fs * I8 * np.exp(p.b_fs * I8**2) * sym_outer(f, s)
    return S + np_volumetric(F, p.kappa)


def np_neo_hookean(F, frame, p: cm.NeoHookean):
    C = F.T @ F
    J = np.linalg.det(F)
    return p.mu * J ** (-2 / 3) * (I3 - np.trace(C) / 3 * np.linalg.inv(C)) + np_volumetric(F, p.kappa)


PAPER = cm.Nordsletten2021()
GUCCIONE = cm.Guccione(C=2.0, b_f=8.0, b_t=2.0, b_fs=4.0, kappa=50.0)
HOLZAPFEL = cm.HolzapfelOgden(kappa=50.0)
NEO = cm.NeoHookean(mu=3.0, kappa=40.0)

LAWS = {
    "paper": (PAPER, lambda F, fr: sum(np_paper(F, fr, PAPER))),
    "guccione": (GUCCIONE, lambda F, fr: np_guccione(F, fr, GUCCIONE)),
    "holzapfel_ogden": (HOLZAPFEL, lambda F, fr: np_holzapfel_ogden(F, fr, HOLZAPFEL)),
    "neo_hookean": (NEO, lambda F, fr: np_neo_hookean(F, fr, NEO)),
}


@pytest.fixture(scope="module")
def point_laws(cell):
    return {name: PointStress(cell, lambda F, f, s, n, law=law: law.S(F, f, s, n)) for name, (law, _) in LAWS.items()}


# ----------------------------------------------------------------------------------------------------------------
# Reference state, objectivity, point responses
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(LAWS))
def test_zero_stress_in_reference_state(point_laws, name):
    for frame in (I3, random_frame()):
        S = point_laws[name](I3, frame)
        assert np.abs(S).max() < 1e-12, f"{name}: S(F=I) = {S}"


def test_zero_stress_in_reference_state_with_active_off(cell):
    law = cm.Myocardium(PAPER, cm.LengthDependentActiveStress(alpha=dolfinx.fem.Constant(cell, 0.0)))
    S = PointStress(cell, lambda F, f, s, n: law.S(F, f, s, n))(I3, random_frame())
    assert np.abs(S).max() < 1e-12


@pytest.mark.parametrize("name", list(LAWS))
def test_objectivity(point_laws, name):
    """S depends on F only through C: S(Q F) = S(F) for rotations Q."""
    for _ in range(4):
        F, Q, frame = random_F(), random_rotation(), random_frame()
        S, S_rot = point_laws[name](F, frame), point_laws[name](Q @ F, frame)
        assert np.abs(S).max() > 1e-3
        np.testing.assert_allclose(S_rot, S, rtol=1e-10, atol=1e-10 * np.abs(S).max())


def test_active_stress_objectivity(cell):
    alpha = 7.0
    S_a = PointStress(cell, lambda F, f, s, n: cm.LengthDependentActiveStress(alpha).S(F, f))
    for _ in range(4):
        F, Q, frame = random_F(0.1), random_rotation(), random_frame()
        np.testing.assert_allclose(S_a(Q @ F, frame), S_a(F, frame), rtol=1e-10, atol=1e-12)


UNIAXIAL = np.diag([1.12, 0.96, 0.955])  # slightly compressible so that S_p / U(J) contribute
SHEAR = I3 + 0.2 * np.outer(I3[0], I3[1])  # simple shear, gamma = 0.2 in the x-y plane


@pytest.mark.parametrize("name", list(LAWS))
@pytest.mark.parametrize("deformation", ["uniaxial", "shear"])
def test_point_response_matches_numpy(point_laws, name, deformation):
    F = UNIAXIAL if deformation == "uniaxial" else SHEAR
    _, reference = LAWS[name]
    for frame in (I3, random_frame()):
        expected = reference(F, frame)
        np.testing.assert_allclose(point_laws[name](F, frame), expected, rtol=1e-10, atol=1e-12)


def test_paper_law_parts_and_symmetry(cell):
    """Each of S_v, S_e, S_p separately matches SPEC 3, and S is symmetric (it is a 2nd PK stress)."""
    parts = {
        "S_v": PointStress(cell, lambda F, f, s, n: PAPER.S_v(F, f, s, n)),
        "S_e": PointStress(cell, lambda F, f, s, n: PAPER.S_e(F)),
        "S_p": PointStress(cell, lambda F, f, s, n: PAPER.S_p(F)),
    }
    F, frame = random_F(), random_frame()
    for (name, ev), expected in zip(parts.items(), np_paper(F, frame, PAPER)):
        S = ev(F, frame)
        np.testing.assert_allclose(S, expected, rtol=1e-10, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(S, S.T, atol=1e-12)


def test_stiffening_in_fibre_direction(point_laws):
    """The fibre direction is the stiff one: stretching along e_f gives more stress than along e_n."""
    for name in ("paper", "guccione", "holzapfel_ogden"):
        S_f = point_laws[name](np.diag([1.1, 1, 1]))[0, 0]
        S_n = point_laws[name](np.diag([1, 1, 1.1]))[2, 2]
        assert S_f > S_n > 0, name


# ----------------------------------------------------------------------------------------------------------------
# Scaling (calibration, SPEC 8) and active stress (SPEC 3)
# ----------------------------------------------------------------------------------------------------------------
def test_scaled_linear_doubles_S_v_and_S_e(cell):
    scaled = PAPER.scaled(linear=2.0, exponential=1.0)
    ev = {
        (law_name, part): PointStress(
            cell,
            lambda F, f, s, n, law=law, part=part: {"S_v": law.S_v(F, f, s, n), "S_e": law.S_e(F), "S_p": law.S_p(F)}[
                part
            ],
        )
        for law_name, law in (("base", PAPER), ("scaled", scaled))
        for part in ("S_v", "S_e", "S_p")
    }
    F, frame = random_F(), random_frame()
    for part, factor in (("S_v", 2.0), ("S_e", 2.0), ("S_p", 1.0)):
        base, new = ev["base", part](F, frame), ev["scaled", part](F, frame)
        assert np.abs(base).max() > 1e-3
        np.testing.assert_allclose(new, factor * base, rtol=1e-12, atol=1e-14, err_msg=part)


def test_scaled_exponential_multiplies_b1_b2(cell):
    scaled = PAPER.scaled(linear=1.5, exponential=1.3)
    ev = PointStress(cell, lambda F, f, s, n: scaled.S(F, f, s, n))
    reference = dataclasses.replace(
        PAPER,
        b1=1.3 * 4.61,
        b2=1.3 * 0.533,
        **{k: 1.5 * getattr(PAPER, k) for k in ("b_ff", "b_ss", "b_nn", "b_fs", "b_fn", "b_sn", "a")},
    )
    F, frame = random_F(), random_frame()
    np.testing.assert_allclose(ev(F, frame), sum(np_paper(F, frame, reference)), rtol=1e-10)


def fibre_stretch_F(lam, f):
    """F = I + (lam - 1) f (x) f: stretch lam along the unit vector f, nothing else."""
    return I3 + (lam - 1.0) * np.outer(f, f)


def test_active_stress_switch_and_formula(cell):
    alpha = 12.0
    S_a = PointStress(cell, lambda F, f, s, n: cm.LengthDependentActiveStress(alpha).S(F, f))
    lam_f = PointStress(cell, lambda F, f, s, n: cm.lambda_f(F, f))
    frame = random_frame()
    for lam in (0.6, 0.75, 0.79, 0.8, 0.8001, 0.85, 0.9, 1.0, 1.15):
        F = fibre_stretch_F(lam, frame[0]) @ (I3 + 0.05 * np.outer(frame[1], frame[2]))  # plus a cross-fibre shear
        assert lam_f(F, frame) == pytest.approx(lam, rel=1e-12)
        S = S_a(F, frame)
        if lam <= 0.8:
            assert np.abs(S).max() == 0.0
        else:
            expected = alpha * np.tanh(3.75 * (lam - 0.8)) ** 2 * (np.outer(frame[0], frame[0]) + I3 / 3)
            np.testing.assert_allclose(S, expected, rtol=1e-9, atol=1e-14)
            assert np.abs(S).max() > 0


def test_active_stress_tangent_is_continuous_at_the_switch(cell):
    """dS_a/dF from UFL is finite, -> 0 at lambda_f = 0.8 from both sides, and matches finite differences above."""
    alpha = 12.0

    def dS_dF(F, f, s, n):
        Fv = ufl.variable(F)
        return ufl.diff(cm.LengthDependentActiveStress(alpha).S(Fv, f), Fv)

    tangent = PointStress(cell, dS_dF)
    S_a = PointStress(cell, lambda F, f, s, n: cm.LengthDependentActiveStress(alpha).S(F, f))
    frame = random_frame()
    norms = {}
    for delta in (-1e-3, -1e-6, 0.0, 1e-6, 1e-4, 1e-3):
        D = tangent(fibre_stretch_F(0.8 + delta, frame[0]), frame)
        assert np.all(np.isfinite(D))
        norms[delta] = np.abs(D).max()
    assert norms[-1e-3] == norms[-1e-6] == 0.0
    assert norms[0.0] < 1e-9 * norms[1e-3]
    # d/dlam tanh^2(3.75 (lam - 0.8)) ~ 2 * 3.75^2 * delta: the tangent vanishes linearly at the switch
    assert norms[1e-6] == pytest.approx(1e-3 * norms[1e-3], rel=0.01)
    assert norms[1e-4] == pytest.approx(0.1 * norms[1e-3], rel=0.05)

    # consistency with a central difference of the stress at lambda_f = 0.9
    F0, dF, h = fibre_stretch_F(0.9, frame[0]), RNG.normal(size=(3, 3)), 1e-6
    fd = (S_a(F0 + h * dF, frame) - S_a(F0 - h * dF, frame)) / (2 * h)
    np.testing.assert_allclose(np.tensordot(tangent(F0, frame), dF, axes=2), fd, rtol=1e-6, atol=1e-8)


def test_constant_active_tension_and_cauchy_stress(cell):
    """S_a = T_a e_f(x)e_f; its Cauchy stress is T_a lambda_f^2 / J f(x)f along the deformed fibre f."""
    T_a = 60.0
    S_a = PointStress(cell, lambda F, f, s, n: cm.ConstantActiveTension(T_a).S(F, f))
    sigma = PointStress(cell, lambda F, f, s, n: cm.cauchy_stress(F, cm.ConstantActiveTension(T_a).S(F, f)))
    F, frame = random_F(), random_frame()
    np.testing.assert_allclose(S_a(F, frame), T_a * np.outer(frame[0], frame[0]), rtol=1e-14)
    Ff = F @ frame[0]
    lam = np.linalg.norm(Ff)
    f = Ff / lam
    np.testing.assert_allclose(sigma(F, frame), T_a * lam**2 / np.linalg.det(F) * np.outer(f, f), rtol=1e-10)


def test_missing_microstructure_is_reported(cell):
    F = dolfinx.fem.Constant(cell, np.eye(3))
    with pytest.raises(ValueError, match="e_s"):
        PAPER.S(F, ufl.as_vector([1.0, 0.0, 0.0]))


# ----------------------------------------------------------------------------------------------------------------
# Tangent consistency of the assembled weak form with spatial coefficients
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fe_setup():
    mesh = dolfinx.mesh.create_unit_cube(MPI.COMM_SELF, 2, 2, 2)
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", 1, (3,)))
    Q = dolfinx.fem.functionspace(mesh, ("Lagrange", 1))
    x = ufl.SpatialCoordinate(mesh)
    # microstructure rotating with depth z (a helix-like frame), as UFL expressions
    theta = 0.8 * (x[2] - 0.5)
    e_f = ufl.as_vector([ufl.cos(theta), ufl.sin(theta), 0.0])
    e_s = ufl.as_vector([-ufl.sin(theta), ufl.cos(theta), 0.0])
    e_n = ufl.as_vector([0.0, 0.0, 1.0])
    # spatial coefficient fields (dolfinx Functions)
    stiffness = dolfinx.fem.Function(Q)
    stiffness.interpolate(lambda X: 1.0 + 2.0 * X[0] * X[1])  # an "infarct-like" stiffening
    activation = dolfinx.fem.Function(Q)
    activation.interpolate(lambda X: 0.3 + 0.7 * X[1])
    # a non-trivial displacement: fibres shortened to lambda_f ~ 0.7 at x = 1, plus random noise
    u = dolfinx.fem.Function(V)
    u.interpolate(
        lambda X: np.vstack([-0.15 * X[0] ** 2 + 0.05 * X[1], 0.08 * X[0] * X[2], 0.1 * X[2] ** 2 - 0.05 * X[1]])
    )
    u.x.array[:] += 0.02 * RNG.uniform(-1, 1, u.x.array.size)
    du = dolfinx.fem.Function(V)
    du.x.array[:] = RNG.uniform(-1, 1, du.x.array.size)
    return dict(mesh=mesh, V=V, u=u, du=du, e_f=e_f, e_s=e_s, e_n=e_n, stiffness=stiffness, activation=activation)


def _tangent_laws(s):
    alpha = dolfinx.fem.Constant(s["mesh"], 20.0) * s["activation"]
    return {
        "paper+active": cm.Myocardium(
            PAPER.scaled(linear=s["stiffness"], exponential=dolfinx.fem.Constant(s["mesh"], 1.1)),
            cm.LengthDependentActiveStress(alpha),
        ),
        "guccione": cm.Guccione(C=2.0 * s["stiffness"], kappa=100.0),
        "holzapfel_ogden+tension": cm.Myocardium(
            cm.HolzapfelOgden(a=0.059 * s["stiffness"], kappa=100.0), cm.ConstantActiveTension(5.0 * s["activation"])
        ),
        "neo_hookean": cm.NeoHookean(mu=s["stiffness"], kappa=50.0),
    }


@pytest.mark.parametrize("name", ["paper+active", "guccione", "holzapfel_ogden+tension", "neo_hookean"])
def test_tangent_matches_finite_difference_of_residual(fe_setup, name):
    s = fe_setup
    law = _tangent_laws(s)[name]
    u, du, V = s["u"], s["du"], s["V"]
    v = ufl.TestFunction(V)
    F = ufl.Identity(3) + ufl.grad(u)
    dx = ufl.dx(domain=s["mesh"], metadata=QUAD)
    residual = ufl.inner(F * law.S(F, s["e_f"], s["e_s"], s["e_n"]), ufl.grad(v)) * dx
    r_form = dolfinx.fem.form(residual)
    J_form = dolfinx.fem.form(ufl.derivative(residual, u, ufl.TrialFunction(V)))

    if name == "paper+active":  # the active switch must be active in part of the domain only
        lam = dolfinx.fem.Expression(cm.lambda_f(F, s["e_f"]), np.array([[0.25, 0.25, 0.25], [0.1, 0.6, 0.2]]))
        cells = np.arange(s["mesh"].topology.index_map(3).size_local, dtype=np.int32)
        values = lam.eval(s["mesh"], cells).ravel()
        assert 0.2 < np.mean(values > 0.8) < 0.9, f"lambda_f range {values.min():.3f}..{values.max():.3f}"

    def assemble_r():
        return dolfinx.fem.assemble_vector(r_form).array.copy()

    J = dolfinx.fem.assemble_matrix(J_form).to_scipy()
    J_du = J @ du.x.array
    u0 = u.x.array.copy()
    h = 1e-6
    u.x.array[:] = u0 + h * du.x.array
    r_plus = assemble_r()
    u.x.array[:] = u0 - h * du.x.array
    r_minus = assemble_r()
    u.x.array[:] = u0
    fd = (r_plus - r_minus) / (2 * h)
    err = np.linalg.norm(J_du - fd) / np.linalg.norm(J_du)
    assert err < 1e-6, f"{name}: relative tangent error {err:.2e}"
    # the check discriminates: the geometric stiffness alone (material tangent dropped) fails it
    if name == "neo_hookean":
        S = law.S(F, None, None, None)
        geometric = dolfinx.fem.form(ufl.inner(ufl.grad(ufl.TrialFunction(V)) * S, ufl.grad(v)) * dx)
        J_wrong = dolfinx.fem.assemble_matrix(geometric).to_scipy() @ du.x.array
        assert np.linalg.norm(J_wrong - fd) / np.linalg.norm(fd) > 1e-2
