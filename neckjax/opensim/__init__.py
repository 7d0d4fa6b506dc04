"""The OpenSim twin and the .osim export (the optional opensim extra)."""
