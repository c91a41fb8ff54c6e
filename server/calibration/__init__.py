"""Calibration: the procedure (Table I), its configuration and background jobs."""
