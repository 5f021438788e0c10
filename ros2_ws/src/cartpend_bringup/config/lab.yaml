# Preset "lab": a realistic tabletop rig, a belt-driven cart on a 1 m rail carrying two aluminium arms
# and a steel bob. The numbers are chosen for such a rig and justified one by one; they are fixed
# here, so that the controllers, the demo and the tests share them.
# Sections: plant.* under /** (every node and `cartpend simulate` read it), the simulator's settings under
# /**/simulator and the controller's under /**/controller (a node reads only /** and its own section; the
# /**/ prefix matches the node in any namespace). Standard ROS 2 parameter YAML: nested keys become dotted
# names (plant.cart_mass, ...); docs/parameters.md lists every parameter.
# The /** section comes last on purpose: rcl resolves a node's parameters section by section in the
# order the sections first appear, and `-p name:=value` on the command line joins the /** section; so
# with /** last, `--params-file <preset> -p controller:=lqr_upright` overrides the preset, as users expect
# (tests/topic/test_param_precedence.py).
/**/simulator:
  ros__parameters:
    mode: realtime              # realtime | lockstep
    physics_rate: 1000.0        # Hz: RK4 at 1 ms resolves the 50 Hz end-stop contact (w h = 0.31)
                                # and the arm modes (the fastest small-angle mode is below 20 rad/s)
    publish_rate: 500.0         # Hz, joint_states: an encoder read-out rate of a servo drive
    force_limit: 40.0           # N, continuous force of a small servo belt drive (about 0.4 N m continuous
                                # torque on a 10 mm pulley radius)
    rail_length: 1.0            # m, total travel: end stops at +-0.5 m
    command_timeout: 0.1        # s, the drive falls back to zero force without a fresh command
    initial_state: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # hanging at rest, the swing-up demo's start
/**/controller:
  ros__parameters:
    controller: trajopt_swingup # the demo: swing up from hanging at rest along an optimised trajectory,
                                # then balance (`cartpend simulate --preset lab --controller
                                # trajopt_swingup` is upright and still after 8 s)
    control_rate: 200.0         # Hz, 5 ms zero-order hold: about 12 samples per time constant of the
                                # fastest unstable upright mode (roughly 15 1/s)
    state_timeout: 0.1          # s, stop commanding without fresh joint_states
    force_limit: 40.0           # N, the actuator limit the controller plans and clips to (the simulator's)
    rail_length: 1.0            # m, the rail the controller keeps to (the simulator's)
/**:
  ros__parameters:
    plant:
      # Cart: an aluminium carriage on a linear guide with the belt clamp and the arm-1 bearing block.
      cart_mass: 1.2            # kg
      # Arms: aluminium tubes (about 12 mm x 1 mm wall: 0.33 kg/m) as uniform slender rods,
      # centre of mass at mid-length, inertia about the centre m L^2 / 12.
      link1_length: 0.30        # m, shoulder C to elbow A
      link1_mass: 0.10          # kg, tube with the elbow bearing
      link1_com: 0.15           # m, L1 / 2
      link1_inertia: 7.5e-4     # kg m^2, 0.10 * 0.30^2 / 12
      link2_length: 0.25        # m, elbow A to the bob centre B (arms together 0.55 m)
      link2_mass: 0.08          # kg
      link2_com: 0.125          # m, L2 / 2
      link2_inertia: 4.1667e-4  # kg m^2, 0.08 * 0.25^2 / 12
      # Bob: a 100 g steel sphere, radius (3 m / (4 pi 7850 kg/m^3))^(1/3) = 14.5 mm, taken as 15 mm;
      # inertia about its centre 2/5 m r^2 = 0.4 * 0.10 * 0.015^2.
      bob_mass: 0.10            # kg
      bob_inertia: 9.0e-6       # kg m^2
      gravity: 9.81             # m/s^2
      # Viscous friction. Cart: belt, pulleys, guide carriage and the motor's reflected damping of a small
      # belt drive, typically a few N s/m (time constant M / beta_C = 0.37 s for the 1.48 kg total mass).
      cart_friction: 4.0        # N s/m
      # Joints: deep-groove ball bearings, a few 1e-4 N m s/rad; the free swing (arm 2 with the bob,
      # about 7.9e-3 kg m^2 about the elbow) then decays over tens of periods, as on real rigs.
      joint1_friction: 2.0e-4   # N m s/rad
      joint2_friction: 2.0e-4   # N m s/rad
      # No springs at the joints (no cables or return springs).
      joint1_stiffness: 0.0     # N m/rad
      joint2_stiffness: 0.0     # N m/rad
