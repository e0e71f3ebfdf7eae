"""Lacero simulated VR client that drives a Lacero server over the network."""

__version__ = "0.1.0"
