"""Baselines reimplemented on the shared contract of `metacard.core`."""
