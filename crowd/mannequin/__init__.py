"""The default templates: our own procedural, skinned and animated mannequins."""
