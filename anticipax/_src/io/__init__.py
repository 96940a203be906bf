"""File formats at the edge (implementation; the public names are in :mod:`anticipax.io`)."""
