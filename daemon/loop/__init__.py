"""The control loop: clocks and pacing, the tick, the run's lifecycle, replay."""
