"""What the companion and the simulator both know of ArduPilot and PX4 on the wire: how each
autopilot numbers its flight modes, and the SITL port layout. It imports neither package, so
both may import it."""
