"""Thin click commands over the library (installed as `keyregion.cli`)."""
