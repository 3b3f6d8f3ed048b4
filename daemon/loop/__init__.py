"""The control loop and what it ticks with: targets and their inbox, orientation groups, limit
ramps, the scheduler and the garbage-collector policy."""
