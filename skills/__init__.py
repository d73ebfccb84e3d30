"""reflexd.skills."""
