"""Exceptions with messages that name the file, the field and what was expected."""

from __future__ import annotations


class CrowdError(Exception):
    """Base of every error `crowd` raises on bad input."""


class GltfError(CrowdError, ValueError):
    """A glTF file that cannot be used: `path`, the glTF `field` (a JSON pointer-like path such
    as ``accessors[3].count``) and what was expected."""

    def __init__(self, path: str, field: str, message: str):
        self.path = str(path)
        self.field = field
        super().__init__(f"{self.path}: {field}: {message}")
