"""``imupipe calibrate``: a board's constants from a recording, into a preset file.

:mod:`.session` reads a log and runs the fits (maths in
:mod:`imupipe.algorithm.calibration_fit`), :mod:`.preset` turns the result into a preset,
:mod:`.guided` walks a user through a live session on a serial port.
"""
