"""Compensators as layers of the command chain: geometric (Eq. 18-25), grid-IDW (Eq. 26-29), elastostatic."""
