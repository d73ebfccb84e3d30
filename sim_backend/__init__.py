"""reflexd.sim_backend."""
