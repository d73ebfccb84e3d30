"""Dynamixel Protocol 2.0 servos on a serial line: codec, bus and the gripper."""
