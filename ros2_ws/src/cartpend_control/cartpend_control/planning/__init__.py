"""Planning: swing-up plans as data (collocation, minimum time from any state), the cached plans the
controllers start from, and a worker that plans off the control path.  Above the design layer,
below the MPC and the controllers."""
