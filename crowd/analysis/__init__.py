"""What a template is: joint roles, segments, the canonical posture and the 21 measurements."""
