"""A stand-in for the ai2thor package in ddn's tests: the Controller's call signatures with
simple grid kinematics and made-up frames, no Unity. Never install it."""

__version__ = "5.0.0+fake"
