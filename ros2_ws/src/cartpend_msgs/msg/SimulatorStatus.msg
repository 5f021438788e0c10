# Status of the simulator node, published periodically.
std_msgs/Header header
float64 sim_time          # s, simulated time
float64 energy            # J, total mechanical energy of the plant
float64 real_time_factor  # simulated seconds per wall-clock second
float64 commanded_force   # N, last force received on force_command
float64 applied_force     # N, force applied to the cart after limits
bool saturated            # commanded force exceeded force_limit
bool rail_contact         # cart is at an end of the rail
bool watchdog_tripped     # no force command within command_timeout
bool paused
bool halted
string mode               # realtime | lockstep
uint64 steps              # physics steps taken since the last reset
uint32 rejected_commands  # commands rejected (non-finite, stale, ...)
string message
uint32 missed_commands        # states that never got their command (lockstep: advanced by the watchdog; realtime: estimated from gaps in the answered stamps)
uint32 out_of_order_commands  # realtime: commands answering an older state than one answered before
uint32 suppressed_nonfinite   # values not published because they were not finite (should stay 0)
float64 max_realtime_factor   # lockstep pacing bound, sim s per wall s (0: unpaced)
