"""Everything that touches OpenGL lives in this package; the rest of `crowd` is pure numpy."""
