"""Shared base layer of clothwm: configuration I/O and small utilities used by all four packages.

Imports nothing heavy and nothing from simcloth, datagen, worldmodel or planners.
"""
