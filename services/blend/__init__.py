"""Blend: Eq. 7 of direct and coupled poses, smoothing, clamping."""
