"""The package version (one place, read by the package root, the CLI and code generation)."""

__version__ = "0.1.0"
