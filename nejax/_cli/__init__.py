"""The `nejax` command line."""
