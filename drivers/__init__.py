"""Links, the armlink MAVLink dialect, and the device drivers (motor controller, transducer board)."""
