"""Physics of the solid problem: cavity volumes, follower pressure, bordered Newton, inflation."""

from __future__ import annotations

import numpy as np
import pytest
import ufl

import heartpatch  # noqa: F401
import dolfinx.fem as fem
import dolfinx.fem.petsc as fem_petsc
from heartpatch.errors import ConfigError, MissingTagError
from heartpatch.geometry import LVParameters, lv_ellipsoid
from heartpatch.inflation import inflate, inflate_to_volume, ramp_at_fixed_volumes
from heartpatch.mechanics import CardiacMechanics
from heartpatch.solver import BorderedNewton, NewtonOptions

LV = LVParameters(r_short_endo=10.0, r_short_epi=15.0, r_long_endo=20.0, r_long_epi=25.0)


def neo_hookean(F, mu=10.0, kappa=200.0):
    """Compressible neo-Hookean S (kPa): an isotropic law keeps these tests independent of the fiber code."""
    C = F.T * F
    J = ufl.det(F)
    Ci = ufl.inv(C)
    return mu * J ** (-2.0 / 3.0) * (ufl.Identity(3) - ufl.tr(C) / 3.0 * Ci) + kappa * (J - 1.0) * J * Ci


def rotation(angles):
    a, b, c = angles
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    Rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@pytest.fixture(scope="module")
def geometry(tmp_path_factory):
    return lv_ellipsoid(LV, resolution="coarse", cache_dir=tmp_path_factory.mktemp("cache"))


def moved_geometry(tmp_path_factory, R, shift):
    geo = lv_ellipsoid(LV, resolution="coarse", cache_dir=tmp_path_factory.mktemp("cache_moved"))
    geo.mesh.geometry.x[:] = geo.mesh.geometry.x @ R.T + shift
    return geo


def test_reference_volume_matches_truncated_ellipsoid(geometry):
    """V = -1/3 int (x - x0) . n over the endocardium equals the half-ellipsoid cavity volume."""
    mech = CardiacMechanics(geometry, neo_hookean, degree=1)
    exact = 2.0 / 3.0 * np.pi * LV.r_short_endo**2 * LV.r_long_endo
    V = mech.cavity_volume("LV")
    assert V > 0
    # a polyhedral inscribed surface under-estimates the smooth cavity by a few percent on a coarse mesh
    assert abs(V - exact) / exact < 0.05


def test_volume_independent_of_position_and_orientation(geometry, tmp_path_factory):
    """The cavity volume must not depend on where the mesh sits or how it is rotated (SPEC 7)."""
    R = rotation((0.4, -1.1, 2.3))
    shift = np.array([31.0, -17.0, 55.0])
    moved = moved_geometry(tmp_path_factory, R, shift)
    a = CardiacMechanics(geometry, neo_hookean, degree=1)
    b = CardiacMechanics(moved, neo_hookean, degree=1)
    Va, Vb = a.cavity_volume("LV"), b.cavity_volume("LV")
    assert Vb == pytest.approx(Va, rel=1e-10)
    # and after a deformation: inflate both by the same pressure
    for m in (a, b):
        inflate(m, BorderedNewton(m), {"LV": 1.0}, steps=2)
    assert b.cavity_volume("LV") == pytest.approx(a.cavity_volume("LV"), rel=1e-7)
    assert a.cavity_volume("LV") > Va * 1.01


def test_volume_derivative_is_pressure_load(geometry):
    """dV/du = -G: the follower pressure does the work p dV (the pressure is the multiplier of the volume)."""
    mech = CardiacMechanics(geometry, neo_hookean, degree=2)
    # a smooth, non-trivial displacement that vanishes on the base z = 0
    mech.u.interpolate(
        lambda x: np.vstack([0.02 * x[2] * np.sin(x[1] / 7), 0.03 * x[2] * np.cos(x[0] / 5), 0.01 * x[2] * x[0] / 10])
    )
    du = fem.Function(mech.V)
    # radial bulging, zero on the base: changes the cavity volume at first order
    du.interpolate(lambda x: -0.01 * x[2] * np.vstack([x[0], x[1], 0.3 * x[0] * np.cos(x[1] / 4)]))
    G = fem_petsc.assemble_vector(mech.G["LV"])
    G.ghostUpdate(addv=1, mode=1)  # ADD, REVERSE
    fem_petsc.set_bc(G, mech.bcs)
    dV_lin = -G.dot(du.x.petsc_vec)
    u0 = mech.u.x.array.copy()
    h = 1e-3
    mech.u.x.array[:] = u0 + h * du.x.array
    Vp = mech.cavity_volume("LV")
    mech.u.x.array[:] = u0 - h * du.x.array
    Vm = mech.cavity_volume("LV")
    mech.u.x.array[:] = u0
    dV_fd = (Vp - Vm) / (2 * h)
    assert abs(dV_fd) > 1.0  # the test direction really changes the volume
    assert dV_lin == pytest.approx(dV_fd, rel=1e-6)


def test_tangent_with_follower_pressure_matches_finite_differences(geometry):
    """K du equals the central difference of the residual, pressure term included."""
    mech = CardiacMechanics(geometry, neo_hookean, degree=1)
    mech.set_pressures({"LV": 2.0})
    mech.u.interpolate(
        lambda x: np.vstack([0.03 * x[2] * np.sin(x[1] / 6), 0.02 * x[2], 0.01 * x[2] * np.cos(x[0] / 8)])
    )
    du = fem.Function(mech.V)
    du.interpolate(lambda x: np.vstack([0.01 * x[2] * np.cos(x[1] / 5), -0.01 * x[2], 0.02 * x[2] * np.sin(x[0] / 3)]))
    A = fem_petsc.assemble_matrix(mech.K)
    A.assemble()
    Kdu = A.createVecLeft()
    A.mult(du.x.petsc_vec, Kdu)

    def residual():
        b = fem_petsc.assemble_vector(mech.R)
        b.ghostUpdate(addv=1, mode=1)
        return b

    u0 = mech.u.x.array.copy()
    h = 1e-5
    mech.u.x.array[:] = u0 + h * du.x.array
    rp = residual()
    mech.u.x.array[:] = u0 - h * du.x.array
    rm = residual()
    mech.u.x.array[:] = u0
    rp.axpy(-1.0, rm)
    rp.scale(1 / (2 * h))
    rp.axpy(-1.0, Kdu)
    assert rp.norm() / Kdu.norm() < 1e-6


def test_pressure_and_volume_control_agree(geometry):
    """Inflating to p gives V; prescribing V gives back p (the multiplier) to solver tolerance."""
    mech = CardiacMechanics(geometry, neo_hookean, degree=1)
    solver = BorderedNewton(mech)
    res = inflate(mech, solver, {"LV": 1.5}, steps=3)
    V_target = res.volume["LV"][-1]
    assert res.pressure["LV"][-1] == pytest.approx(1.5)
    assert np.all(np.diff(res.volume["LV"]) > 0), "volume must grow with pressure"

    mech2 = CardiacMechanics(geometry, neo_hookean, degree=1)
    res2 = inflate_to_volume(mech2, BorderedNewton(mech2), {"LV": V_target}, steps=3)
    assert res2.volume["LV"][-1] == pytest.approx(V_target, rel=1e-8)
    assert res2.pressure["LV"][-1] == pytest.approx(1.5, rel=1e-5)
    # the two pressure-volume curves lie on the same passive curve
    p_interp = np.interp(res2.volume["LV"], res.volume["LV"], res.pressure["LV"])
    assert np.allclose(p_interp, res2.pressure["LV"], rtol=0.05, atol=0.02)


def test_isovolumic_ramp_holds_the_volume_and_matches_pressure_control(geometry):
    """Stiffening the wall at fixed cavity volume raises the multiplier pressure; inflating the stiffer wall to
    that pressure gives back the held volume (the same state, reached by the other control)."""
    mu = fem.Constant(geometry.mesh, 10.0)
    mech = CardiacMechanics(geometry, lambda F: neo_hookean(F, mu=mu), degree=1)
    solver = BorderedNewton(mech)
    inflate(mech, solver, {"LV": 1.0}, steps=3)
    V_held = mech.cavity_volumes()["LV"]

    def stiffen(lam):
        mu.value = 10.0 * (1.0 + lam)

    res = ramp_at_fixed_volumes(mech, solver, stiffen, ["LV"], steps=3)
    assert np.allclose(res.volume["LV"], V_held, rtol=1e-8)
    assert np.all(np.diff(res.pressure["LV"]) > 0), "a stiffer wall needs more pressure at the same volume"
    p_stiff = res.pressure["LV"][-1]
    assert p_stiff > 1.2

    mech2 = CardiacMechanics(geometry, lambda F: neo_hookean(F, mu=20.0), degree=1)
    res2 = inflate(mech2, BorderedNewton(mech2), {"LV": p_stiff}, steps=4)
    assert res2.volume["LV"][-1] == pytest.approx(V_held, rel=1e-5)
    with pytest.raises(ConfigError, match="no cavity"):
        ramp_at_fixed_volumes(mech, solver, stiffen, ["RV"])


def test_modified_newton_reaches_the_full_newton_solution(geometry):
    """Reusing the factorization changes the path, not the converged state."""
    states = []
    stats = []
    for reuse in (True, False):
        mech = CardiacMechanics(geometry, neo_hookean, degree=1)
        solver = BorderedNewton(mech, NewtonOptions(reuse_jacobian=reuse))
        inflate(mech, solver, {"LV": 2.0}, steps=4)
        states.append(mech.u.x.array.copy())
        stats.append(solver.stats)
    assert np.allclose(states[0], states[1], atol=1e-7 * np.abs(states[1]).max())
    assert stats[0].jacobian_assemblies < stats[1].jacobian_assemblies


def test_inflation_errors(geometry):
    mech = CardiacMechanics(geometry, neo_hookean, degree=1)
    with pytest.raises(ConfigError, match="no cavity"):
        inflate(mech, BorderedNewton(mech), {"RV": 1.0})
    with pytest.raises(ConfigError, match="steps"):
        inflate(mech, BorderedNewton(mech), {"LV": 1.0}, steps=0)
    with pytest.raises(MissingTagError, match="RV_ENDO"):
        CardiacMechanics(geometry, neo_hookean, degree=1, cavities=["LV", "RV"])
