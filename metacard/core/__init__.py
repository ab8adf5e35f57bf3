"""The shared contract and building blocks of every method (imports torch and numpy only)."""
