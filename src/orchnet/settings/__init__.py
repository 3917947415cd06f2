"""Typed configuration sections, one module per area, kept free of heavy imports."""
