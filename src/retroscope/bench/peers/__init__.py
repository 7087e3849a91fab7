"""Peers of the stitch bench that run in their own environments (scripts; nothing here imports RetroScope)."""
