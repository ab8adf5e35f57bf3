"""How one run learns: vectorised envs, collection, the meta-test protocol, the off- and on-policy loops.

Imports the config and suites; never the store, `harness.run` or `harness.studies`."""
