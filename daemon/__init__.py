"""reflexd.daemon."""
