"""The pipeline's stages, one module each (declaration + work)."""
