"""Lacero server: networked soft-body simulation and tearing for VR."""

__version__ = "0.1.0"
