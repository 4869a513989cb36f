"""Camera conventions, projection, and the geometry of frame pairs (angles, baselines, co-visibility)."""
