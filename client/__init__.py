"""The typed HTTP client of the trajectory service (needs only httpx and trajlib)."""
