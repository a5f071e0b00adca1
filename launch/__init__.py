"""Thin absl entrypoints; each calls one library function."""
