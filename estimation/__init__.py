"""Estimation of hand pose from volume data: silhouettes, shape-from-silhouette, ECM, tracking."""

__all__: list[str] = []
