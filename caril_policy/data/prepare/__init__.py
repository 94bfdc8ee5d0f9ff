"""caril-prepare: the paper's preprocessing of a raw dataset: frame balancing and the episode split,
mirrored frames written as train/test LeRobotDatasets, and their summary."""
