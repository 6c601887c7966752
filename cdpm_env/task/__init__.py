"""The compensation task: target trajectories and grids (Sections 3.2.2, 4.2) and ISO 9283 metrics (Eq. 30)."""
