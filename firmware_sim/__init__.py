"""Loopback firmware simulator: the motor controller (regulator level) and the transducer board.

It shares only the dialect (drivers.armlink) with the host, never bridge/, so a bug on one side cannot
hide the same bug on the other.
"""
