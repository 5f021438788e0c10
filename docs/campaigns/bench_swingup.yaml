# The swing-up Monte Carlo of bench/bench_trajopt.py and bench/bench_nmpc.py as a campaign:
#   cartpend evaluate --campaign docs/campaigns/bench_swingup.yaml --out out/mc_swingup
# run i meets the plant and the noise of run i there (the one draw: run i from default_rng([seed, i])).
preset: lab
controllers: [nmpc, trajopt_swingup]
runs: 200
seed: 20251213
t_final: 4.6
perturb: {plant: 0.10, noise: 1.0, delay: 1}
initial: hanging
success: {criterion: within, within: 2.5, hold: 2.0, tol: 0.05}
