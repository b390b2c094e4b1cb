"""Sized bodies: the size deformation, the fit to measurements, populations and avatar export."""
