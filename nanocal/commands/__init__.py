"""Command layer: one module per command; options in, report folder out."""
