"""The simulated Kambara: truth vehicle, autopilot, sensors, scenarios, the run loop and the
`kambara sim` command (see tools/sim/run.py for the clocks and the event stream)."""
