"""Identification from rig measurements: rigid (Eq. 18-20), elastostatic, and measurement planning."""
