"""Suites, collection, training loops, the meta-test protocol, tracking and the CLI."""
