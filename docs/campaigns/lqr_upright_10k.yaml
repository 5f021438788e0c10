# bench/bench_evaluate.py's big campaign (10,000 runs of lqr_upright from random states near
# upright) as a file, so that it can be stopped and continued with --resume:
#   cartpend evaluate --campaign docs/campaigns/lqr_upright_10k.yaml --workers 2 --out out/lqr_10k [--resume]
# = bench_evaluate.campaign(10000, seed=2): cart +-5 cm, both arms +-0.1 rad from upright, at rest;
# +-10 % on every plant parameter, the bench noise, one period of delay; 5 s per run (1000 periods);
# success = upright for the last 2 s, never at an end stop.
preset: lab
controllers: [lqr_upright]
runs: 10000
seed: 2
t_final: 5.0
perturb: {plant: 0.10, noise: 1.0, delay: 1}
initial:
  centre: [0.0, 3.141592653589793, 0.0, 0.0, 0.0, 0.0]
  half_width: [0.05, 0.1, 0.1, 0.0, 0.0, 0.0]
success: {criterion: final, hold: 2.0}
