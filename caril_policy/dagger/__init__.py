"""Confidence-triggered data aggregation (``caril-dagger``): rounds of driving, expert labels for the states
a strategy picks, appending them to the training LeRobotDataset, and continued training with lerobot-train."""
