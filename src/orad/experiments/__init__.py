"""Experiments at scale: grid specs (spec.py) and their presets (presets/*.toml)."""
