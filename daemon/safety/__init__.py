"""The safety supervisor: states, checks and the stop ramp."""
