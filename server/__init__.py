"""HTTP service over a trajectory library (to be built; see the service issue)."""
