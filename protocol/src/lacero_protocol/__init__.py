"""Lacero wire protocol: message types and codecs shared by the server and clients."""

__version__ = "0.1.0"
