"""Experiments: executors on the virtual clock and live, the robot model, run metrics."""
