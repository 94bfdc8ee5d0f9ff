"""Closed loop: the arm table, the conditions, the rollout of trials in the driving world, each trial's
metrics, and the arm x run jobs that drive them (in this process or a pool of workers)."""
