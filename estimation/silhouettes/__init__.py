"""Silhouettes from color (Horprasert background model) and thermal (temperature window) cameras."""

__all__: list[str] = []
