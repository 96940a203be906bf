"""Seeing responses: the browser viewer, PNG plots, and the scenes both draw from."""
