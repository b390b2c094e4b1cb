"""crowd: GPU crowds of differently sized, animated people from one skinned template."""

__version__ = "0.1.0"
