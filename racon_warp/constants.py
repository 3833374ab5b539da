"""Constants that several layers share, named once (standard library only: the CLI imports it)."""

CONTROL_HZ = 30.0
"""Control rate [Hz] of the environment and of motion databases (the paper's clock): one control
step, one database frame, 1/30 s."""
