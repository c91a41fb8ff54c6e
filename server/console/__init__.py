"""The console service and its parts: the control lease, records (runs, paths, parameter sets),
runs and their ends, the e-stop and jog controls, faults and the event log, calibration jobs.
``omniball.server.app.open_console`` builds them."""
