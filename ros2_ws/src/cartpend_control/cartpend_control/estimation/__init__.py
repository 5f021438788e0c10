"""Estimation: the state predicted under the commands in flight, the model-based Kalman filter for
drivers without velocities, and the online identification of the plant's lumped constants.  Above
the shared numerics, below the MPC and the controllers."""
