"""The console service: runs, records (paths, parameter sets), the event log and the control lease."""
