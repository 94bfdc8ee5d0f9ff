"""Datasets: collect (demonstrations -> raw LeRobotDataset), prepare (the paper's preprocessing), hub
(cards, push and pull); lerobot_io and metadata are the conventions all three share."""
