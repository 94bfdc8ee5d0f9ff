"""caril-collect: the collection plan, DART episodes in the driving world, crash-safe shards recorded by
workers, and their aggregation into one raw LeRobotDataset."""
