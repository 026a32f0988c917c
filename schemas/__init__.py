"""Shard schemas: every on-disk field of every stage, declared once (installed as ``lyftprep.schemas``).

See ``README.md`` in this folder for the on-disk layout each declaration describes.
"""
