"""The control loop and what it drives: run sources, the hosts (thread or child
process), the typed command channel, the hardware it opens."""
