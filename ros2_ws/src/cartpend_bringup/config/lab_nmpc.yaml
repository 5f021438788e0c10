# Preset "lab_nmpc": an overlay on the lab preset (config/lab.yaml: every plant and simulator number the
# same, and the controller settings it does not change here) with the nonlinear MPC swing-up set up for
# real time on this kind of machine: one IPOPT solve takes about 9 ms, more than the 5 ms period of 200 Hz,
# so the controller runs at 50 Hz and is told that its force acts about 12 ms after the state it answers
# (docs/swingup.md "Real time"). `cartpend demo --preset lab_nmpc`.
# Load it after lab.yaml, e.g. `controller --ros-args --params-file lab.yaml --params-file lab_nmpc.yaml`;
# the cartpend tools do that from the next line (cartpend_bringup.presets.preset_files).
# cartpend-overlay-on: lab
/**/controller:
  ros__parameters:
    controller: nmpc            # swing up along the trajopt_swingup nominal by nonlinear MPC, then balance
    control_rate: 50.0          # Hz: the solve (about 9 ms, p95 12 ms on the 2-core dev machine) fits the period
    nmpc:
      latency: 0.012            # s from a state's stamp to its force acting (solve + transport), < 1 / control_rate
