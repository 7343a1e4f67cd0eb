"""vitrina: a few phone photos of a product -> a real-time 3D scene for VR advertising."""
import os

# Numba's default search tries TBB first; the TBB here is too old for it and every process printed a
# warning before falling back. OpenMP is what it falls back to anyway (a user's setting wins).
os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

__version__ = "0.1.0"
