# bench/bench_controllers.py's lqr_upright Monte Carlo as a campaign (starts cycling through the four
# 0.1 rad sign combinations):
#   cartpend evaluate --campaign docs/campaigns/bench_lqr_upright.yaml --out out/mc_lqr_upright
preset: lab
controllers: [lqr_upright]
runs: 200
seed: 1
t_final: 5.0
perturb: {plant: 0.10, noise: 1.0, delay: 1}
initial:
  cycle:
    - [0.0, 3.241592653589793, 0.1, 0.0, 0.0, 0.0]
    - [0.0, 3.241592653589793, -0.1, 0.0, 0.0, 0.0]
    - [0.0, 3.041592653589793, 0.1, 0.0, 0.0, 0.0]
    - [0.0, 3.041592653589793, -0.1, 0.0, 0.0, 0.0]
success: {criterion: final, within: null, hold: 2.0}
