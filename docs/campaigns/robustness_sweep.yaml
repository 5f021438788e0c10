# A robustness curve: every range (plant errors, noise, push) scaled by a level per run; pushes on the
# bob at a random time, the force limit drawn between 80 and 100 %, one or two periods of delay.
#   cartpend evaluate --campaign docs/campaigns/robustness_sweep.yaml --controller lqr_upright --out out/sweep
preset: lab
controllers: [lqr_upright]
runs: 400
seed: 3
t_final: 5.0
levels: [0.5, 1.0, 2.0, 3.0]
perturb:
  plant: 0.10
  noise: 1.0
  delay: [1, 2]
  force_scale: [0.8, 1.0]
  push: {time: [1.0, 2.0], impulse: [-0.03, 0.03]}
initial: {centre: [0.0, 3.141592653589793, 0.0, 0.0, 0.0, 0.0], half_width: [0.05, 0.1, 0.1, 0.0, 0.0, 0.0]}
success: {criterion: final, within: null, hold: 2.0}
