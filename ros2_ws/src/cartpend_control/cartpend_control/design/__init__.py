"""Design: linear (LQR, discretisation, TVLQR), energy shaping and partial feedback
linearisation, region-of-attraction estimates.  Above the shared numerics, below planning,
estimation and the controllers."""
