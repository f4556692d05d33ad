"""soma: from surface observations (ArUco marker suits) to muscle anatomy."""

__version__ = "0.1.0"
