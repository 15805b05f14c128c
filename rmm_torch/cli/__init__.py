"""Command-line entry points (Hydra lives only here)."""
