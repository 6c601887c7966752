"""The simulated rig: scenarios (design, hidden truth, sensor), the quasi-static and pymunk rigs, rendering."""
