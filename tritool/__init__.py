"""tritool: multi-camera driving logs -> sharded Arrow -> triplane autoencoder -> tokens."""

__version__ = "0.1.0"
