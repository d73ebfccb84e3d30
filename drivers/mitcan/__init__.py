"""MIT-mode CAN joint actuators (python-can): codec and the actuator backend."""
