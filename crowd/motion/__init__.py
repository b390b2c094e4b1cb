"""Animation and skinning on the CPU: the numpy references of pose.comp and skin.comp."""
