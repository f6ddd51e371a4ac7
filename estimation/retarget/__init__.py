"""Retargeting tracked human hand poses onto robot hands."""
