"""What one run is: its typed config (`run_config`), the named budgets, presets and the method registry.

Nothing here collects data or trains; `harness.training` and `harness.run` read these values."""
