"""vitrina: a few phone photos of a product -> a real-time 3D scene for VR advertising."""

__version__ = "0.1.0"
