"""Whole jobs made of stages: the demo."""
