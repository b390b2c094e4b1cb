"""Files in and out: glTF, PNG, atomic writes, the shipped resources."""
