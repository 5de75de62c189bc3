"""Built-in layouts (TOML), shipped as the package data ``magfilter.builtin.layouts``."""
