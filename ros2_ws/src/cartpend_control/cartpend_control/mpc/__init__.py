"""The tracking MPC problem both MPC controllers solve (reference, grid, phases, latency).
Above planning and estimation, below the controllers."""
