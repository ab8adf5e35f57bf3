"""MetaCARD (Wang et al., AAAI 2024) and the shared meta-RL method core."""
