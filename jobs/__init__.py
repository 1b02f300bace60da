"""Offline batch jobs: the demo and the library builder."""
