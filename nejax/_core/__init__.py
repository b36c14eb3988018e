"""Shared infrastructure: types, argument checks, compiled programs, caches, progress, options."""
