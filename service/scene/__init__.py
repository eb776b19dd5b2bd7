"""Scenes: clouds reconstructed in tiles, meshed as one seamless surface."""
