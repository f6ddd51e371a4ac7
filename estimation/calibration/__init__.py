"""Calibrating the hand model to a user's own hand from a short sequence."""
