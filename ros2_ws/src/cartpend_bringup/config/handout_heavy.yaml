# Preset "handout_heavy": the handout's second run, the reference run with a heavy bob, m_B = 20 kg
# (docs/model.md); everything else as in handout.yaml:
#   m_C = 200 kg, m_B = 20 kg, L1 = L2 = 1 m, Gz = 1 kg m^2, G = 10 m/s^2, beta_C = 0,
#   beta_A = beta_B = 10 N m s/rad, k_A = k_B = 0, massless arms; ode45 over t in [0, 10] s
#   from [0, 0, pi/4, 0, 0, 0] (only the second arm's angle non-zero), f_x = 0.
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
    physics_rate: 1000.0        # Hz, RK4 steps of 1 ms (swing about 2 rad/s, friction decay 50-60 1/s)
    publish_rate: 100.0         # Hz, joint_states
    force_limit: 2000.0         # N; the handout has no actuator limit, and
                                # 2000 N is 10 m/s^2 on the 200 kg cart, more than any controller here asks
    rail_length: 20.0           # m, end stops at +-10 m: the handout has no rail (the two free runs move the
                                # cart by 0.012 m and 0.13 m), so the stops only catch runaway runs
    command_timeout: 0.1        # s, force falls back to 0 without a fresh command
    initial_state: [0.0, 0.0, 0.7853981633974483, 0.0, 0.0, 0.0]   # the handout's x0, pi/4 elbow
/**/controller:
  ros__parameters:
    controller: lqr_hanging     # regulate about hanging at rest, the natural companion of the free run
    control_rate: 200.0         # Hz, 5 ms zero-order hold: 600 samples per 3 s swing period
    state_timeout: 0.1          # s, stop commanding without fresh joint_states
    force_limit: 2000.0         # N, the actuator limit the controller plans and clips to (the simulator's)
    rail_length: 20.0           # m, the rail the controller keeps to (the simulator's)
/**:
  ros__parameters:
    plant:
      cart_mass: 200.0          # m_C, kg
      bob_mass: 20.0            # m_B, kg (the heavy variant)
      link1_length: 1.0         # L1, m
      link2_length: 1.0         # L2, m
      bob_inertia: 1.0          # Gz, kg m^2
      gravity: 10.0             # G, m/s^2 (the handout rounds g to 10)
      cart_friction: 0.0        # beta_C, N s/m (none in the handout: horizontal momentum is conserved)
      joint1_friction: 10.0     # beta_A, N m s/rad
      joint2_friction: 10.0     # beta_B, N m s/rad
      joint1_stiffness: 0.0     # k_A, N m/rad
      joint2_stiffness: 0.0     # k_B, N m/rad
      link1_mass: 0.0           # the handout's arms are massless: the generalisation is off
      link1_com: 0.0
      link1_inertia: 0.0
      link2_mass: 0.0
      link2_com: 0.0
      link2_inertia: 0.0
