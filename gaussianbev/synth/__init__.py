"""Procedural multi-camera driving world: the project's training, test and demo data (torch-free)."""
