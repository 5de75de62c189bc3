"""Built-in scenarios (TOML), shipped as the package data ``magfilter.builtin``."""
