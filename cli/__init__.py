"""The `gbev` command line."""
