"""The maths of motion: the second-order follower, quaternions and orientations, the step
response, the target shaper and the tuning parameters. Pure numpy: imports nothing else of the
daemon."""
