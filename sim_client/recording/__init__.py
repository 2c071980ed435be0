"""Episode recordings: the per-episode MCAP recorder and its Foxglove scene, the file check,
the recovery of a cut file, and videos of the camera views."""
