"""Offline generators (ligament placement from the meshes, the synthetic cohort); not imported at run
time."""
