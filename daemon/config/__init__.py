"""The daemon's configuration: TOML sections, their values and validation."""
