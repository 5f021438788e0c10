"""The cart with a double pendulum as a MuJoCo model (MJCF), for the benchmarks only.

The same plant as cartpend_sim.model.dynamics, built from a PlantParams:

* a slide joint ``cart_slider`` along world x for the cart (q1), a hinge ``shoulder`` at the cart
  (q2) and a hinge ``elbow`` at the end of arm 1 (q3, relative to arm 1); both hinges turn about
  world -y, so that with gravity along -z the bob sits at
  x = q1 + L1 sin q2 + L2 sin(q2 + q3), z = -(L1 cos q2 + L2 cos(q2 + q3)) as in docs/model.md;
* each arm a body with its mass, centre of mass (on the arm, ``link*_com`` from its proximal
  joint) and inertia about the hinge axis at the centre of mass; the bob a body welded at the end
  of arm 2 with ``bob_mass`` and ``bob_inertia`` (Gz) about the hinge axis;
* where the plant's arms are massless (the handout's model), MuJoCo needs a mass: the arm gets
  ``tiny`` times the bob's mass at mid-arm with the inertia of a uniform rod (an approximation
  of relative size ~tiny; the benchmark prints the resulting difference);
* viscous friction as joint ``damping``, the springs as joint ``stiffness`` (rest angle 0), the
  actuator force as a ``motor`` on the slide (gear 1, unlimited), no armature, no geoms and
  contacts disabled, the RK4 integrator at the given timestep.

MuJoCo needs every body's inertia to be positive; a zero value (the cart's rotational inertia,
which no joint uses, or Gz = 0) becomes ``tiny`` times a natural scale, which cannot affect the
motion (cart) or changes it by ~tiny (bob).
"""
from __future__ import annotations

import numpy as np

from cartpend_sim.model.params import PlantParams

__all__ = ["mjcf", "build", "set_state", "get_state"]

JOINTS = ("cart_slider", "shoulder", "elbow")


def mjcf(p: PlantParams, timestep: float, *, tiny: float = 1e-6) -> str:
    """MJCF text of the plant with RK4 at ``timestep`` (s); see the module docstring."""
    if not timestep > 0:
        raise ValueError(f"timestep must be > 0 s, got {timestep!r}")
    mb = p.bob_mass

    def arm(mass, com, inertia, length):
        if mass == 0.0 and inertia == 0.0:      # massless arm of the handout's model
            m = tiny * mb
            return m, length / 2.0, m * length**2 / 12.0
        return mass, com, max(inertia, tiny * mb * length**2)

    m1, c1, i1 = arm(p.link1_mass, p.link1_com, p.link1_inertia, p.link1_length)
    m2, c2, i2 = arm(p.link2_mass, p.link2_com, p.link2_inertia, p.link2_length)
    gz = p.bob_inertia if p.bob_inertia > 0.0 else tiny * mb * p.link2_length**2
    cart_rot = tiny * p.cart_mass            # no joint rotates the cart

    def inertial(mass, z, inertia):
        return (f'<inertial pos="0 0 {-z!r}" mass="{mass!r}" '
                f'diaginertia="{inertia!r} {inertia!r} {inertia!r}"/>')

    return f"""<mujoco model="cartpend">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="{timestep!r}" integrator="RK4" gravity="0 0 {-p.gravity!r}">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="cart">
      {inertial(p.cart_mass, 0.0, cart_rot)}
      <joint name="cart_slider" type="slide" axis="1 0 0" damping="{p.cart_friction!r}"/>
      <body name="arm1">
        {inertial(m1, c1, i1)}
        <joint name="shoulder" type="hinge" axis="0 -1 0" damping="{p.joint1_friction!r}"
               stiffness="{p.joint1_stiffness!r}" springref="0"/>
        <body name="arm2" pos="0 0 {-p.link1_length!r}">
          {inertial(m2, c2, i2)}
          <joint name="elbow" type="hinge" axis="0 -1 0" damping="{p.joint2_friction!r}"
                 stiffness="{p.joint2_stiffness!r}" springref="0"/>
          <body name="bob" pos="0 0 {-p.link2_length!r}">
            {inertial(mb, 0.0, gz)}
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="cart_force" joint="cart_slider" gear="1"/>
  </actuator>
</mujoco>
"""


def build(p: PlantParams, timestep: float, *, tiny: float = 1e-6):
    """(MjModel, MjData) of the plant; raises ImportError if mujoco is missing."""
    try:
        import mujoco
    except ImportError as exc:  # pragma: no cover - mujoco is a pinned bench dependency
        raise ImportError("bench/mujoco_model.py needs mujoco (pinned in requirements.txt)") from exc
    model = mujoco.MjModel.from_xml_string(mjcf(p, timestep, tiny=tiny))
    assert model.nq == model.nv == 3 and model.nu == 1
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    return model, mujoco.MjData(model)


def effective_plant(p: PlantParams, *, tiny: float = 1e-6) -> PlantParams:
    """The PlantParams of exactly the MuJoCo model (the tiny arm masses included).

    Used to show that MuJoCo and our model agree to rounding once they describe the same bodies.
    """
    mb = p.bob_mass
    kw = {}
    for i, length in ((1, p.link1_length), (2, p.link2_length)):
        mass, inertia = getattr(p, f"link{i}_mass"), getattr(p, f"link{i}_inertia")
        if mass == 0.0 and inertia == 0.0:
            m = tiny * mb
            kw.update({f"link{i}_mass": m, f"link{i}_com": length / 2.0,
                       f"link{i}_inertia": m * length**2 / 12.0})
        else:
            kw[f"link{i}_inertia"] = max(inertia, tiny * mb * length**2)
    if p.bob_inertia == 0.0:
        kw["bob_inertia"] = tiny * mb * p.link2_length**2
    return p.replace(**kw)


def set_state(model, data, x, force: float = 0.0) -> None:
    """Put state x = [q1, q2, q3, q1', q2', q3'] and the cart force (N) into ``data``."""
    import mujoco

    x = np.asarray(x, dtype=float)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = x[:3]
    data.qvel[:] = x[3:]
    data.ctrl[0] = force
    mujoco.mj_forward(model, data)


def get_state(data) -> np.ndarray:
    """State [q1, q2, q3, q1', q2', q3'] of ``data``."""
    return np.concatenate([data.qpos, data.qvel])
