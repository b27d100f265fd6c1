"""The torchsph version (its own module, so every layer can read it without importing the package)."""

__version__ = "0.1.0"
