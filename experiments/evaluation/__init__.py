"""The evaluation protocol (every policy on the same starts), its statistics and its figures."""
