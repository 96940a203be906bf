"""Post-impact dynamics (implementation; the public names are in :mod:`anticipax.dynamics`)."""
