"""reflexd.drivers."""
