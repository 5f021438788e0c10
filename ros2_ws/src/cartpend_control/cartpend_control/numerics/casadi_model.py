r"""The plant's equations of motion in CasADi symbols: the one CasADi model of the controllers.

Built from the one body of the equations (:mod:`cartpend_sim.model.equations`, the same expressions
as :mod:`cartpend_sim.model.dynamics` and the compiled kernels of :mod:`cartpend_sim.model.fast`) on
SX symbols: lumped mass properties, Christoffel Coriolis vector, LDL^T solve of H q'' = rhs, no
inverse.  The collocation and minimum-time planners, the MPC's prediction and the identification all
build on :func:`casadi_model`; their RK4 is :func:`cartpend_sim.integrate.stepper.rk4` on these
symbols (:func:`rk4_flow`).  No rclpy.
"""
from __future__ import annotations

import math

from cartpend_sim.integrate.stepper import rk4
from cartpend_sim.model import equations as eq
from cartpend_sim.model.params import PlantParams

__all__ = ["RK4_STEP", "casadi_model", "rk4_flow"]

#: s, the longest RK4 step of a prediction (the fastest upright mode of lab is 16.7 1/s:
#: h lambda = 0.21, well inside the stability and accuracy of RK4)
RK4_STEP = 0.0125


def casadi_model(plant: PlantParams, constants=None):
    """The plant's equations of motion as CasADi functions (SX).

    ``constants``: None (the plant's twelve lumped constants, ``plant.lumped``, as numbers) or
    twelve CasADi SX symbols (or an SX 12-vector) in the order of
    :func:`cartpend_sim.model.equations.constants`: then every Function below takes them as a last
    argument ``k`` (a model whose parameters change at run time without a rebuild).

    Returns
    -------
    dict of ``casadi.Function``:
        ``mass_matrix(q) -> H (3x3)``, ``coriolis_vector(q, qd) -> C q'``,
        ``gravity_vector(q) -> f(q)``, ``friction_spring(q, qd) -> B q' + K q``,
        ``forward_dynamics(q, qd, u) -> q''``, ``state_derivative(x, u) -> x'``.
    """
    import casadi as ca

    if constants is None:
        k, extra, names = plant.lumped, [], []
    else:
        ksym = constants if isinstance(constants, ca.SX) else ca.vertcat(*constants)
        if ksym.numel() != 12 or not ksym.is_valid_input():
            raise ValueError("casadi_model: constants must be twelve SX symbols")
        k, extra, names = [ksym[i] for i in range(12)], [ksym], ["k"]
    q = ca.SX.sym("q", 3)
    qd = ca.SX.sym("qd", 3)
    u = ca.SX.sym("u")
    s2, c2, s3, c3 = ca.sin(q[1]), ca.cos(q[1]), ca.sin(q[2]), ca.cos(q[2])
    s23, c23 = ca.sin(q[1] + q[2]), ca.cos(q[1] + q[2])
    h11, h12, h13, h22, h23, h33 = eq.mass_matrix(k, c2, c3, c23)
    H = ca.vertcat(ca.horzcat(h11, h12, h13), ca.horzcat(h12, h22, h23), ca.horzcat(h13, h23, h33))
    cor = ca.vertcat(*eq.coriolis_vector(k, s2, s3, s23, qd[1], qd[2]))
    grav = ca.vertcat(*eq.gravity_vector(k, s2, s23))
    fric = ca.vertcat(*eq.friction_spring(k, q[1], q[2], qd[0], qd[1], qd[2]))
    qdd = ca.vertcat(*eq.accel(k, q[1], q[2], s2, c2, s3, c3, s23, c23, qd[0], qd[1], qd[2], u))

    x = ca.SX.sym("x", 6)
    fd = ca.Function("forward_dynamics", [q, qd, u] + extra, [qdd], ["q", "qd", "u"] + names, ["qdd"])
    xdot = ca.vertcat(x[3:], fd(x[:3], x[3:], u, *extra))
    return {
        "mass_matrix": ca.Function("mass_matrix", [q] + extra, [H], ["q"] + names, ["H"]),
        "coriolis_vector": ca.Function("coriolis_vector", [q, qd] + extra, [cor], ["q", "qd"] + names,
                                       ["c"]),
        "gravity_vector": ca.Function("gravity_vector", [q] + extra, [grav], ["q"] + names, ["f"]),
        "friction_spring": ca.Function("friction_spring", [q, qd] + extra, [fric],
                                       ["q", "qd"] + names, ["d"]),
        "forward_dynamics": fd,
        "state_derivative": ca.Function("state_derivative", [x, u] + extra, [xdot],
                                        ["x", "u"] + names, ["xdot"]),
    }


def rk4_flow(f, x, u, length, steps: int | None = None):
    """CasADi expression of the state after ``length`` s from x under the force u held, by equal RK4
    steps (:func:`cartpend_sim.integrate.stepper.rk4`) of at most :data:`RK4_STEP`, or ``steps`` of
    them (``length`` may then be a symbol); ``f(x, u)`` is the state derivative."""
    if steps is None:
        steps = max(1, int(math.ceil(float(length) / RK4_STEP - 1e-9)))
    h = length / steps
    for _ in range(steps):
        x = rk4(f, x, u, h)
    return x
