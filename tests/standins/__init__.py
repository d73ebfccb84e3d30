"""Stand-ins that play the devices for the driver tests: a stub libHD, a Dynamixel
servo on a pty, an MIT-mode motor on a virtual CAN bus."""
