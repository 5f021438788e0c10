# Status of the controller node, published periodically.
std_msgs/Header header
string controller     # name of the active controller
string phase          # controller-specific phase, e.g. swingup | catch | balance
float64 energy_error  # J, energy error of the swing-up (0 when not applicable)
float64 force         # N, last force sent on force_command
bool saturated        # the requested force exceeded force_limit
bool state_stale      # no joint_states within state_timeout
string message
# Timing of the state path (see docs/driver-contract.md), over the last 2048 evaluations / commands:
float64 state_age_p50_ms   # ms, age of the evaluated states (receive and queueing), median
float64 state_age_p99_ms   # ms, 99th percentile
float64 latency_p50_ms     # ms, state stamp to the publication of the command answering it, median
float64 latency_p99_ms     # ms, 99th percentile
uint64 states_missed       # joint_states missing from the stream (gaps in the stamps), total
