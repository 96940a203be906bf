"""Seeing responses: a standalone browser viewer (:func:`write_viewer`) and PNG plots
(:func:`plot_response`, :func:`metrics_plot`, :func:`tuning_plot`), both drawn from one
:class:`Scene` per response."""

from .._src.viz.files import response_files, scenes_from_files
from .._src.viz.html import scene_json, viewer_html, write_viewer
from .._src.viz.plots import (balance_plot, filmstrip, metrics_plot, offsets_plot, plot_response,
                              tuning_plot)
from .._src.viz.scene import Phase, Scene, convex_hull, make_scene, phases

__all__ = ["Phase", "Scene", "make_scene", "phases", "convex_hull", "scene_json", "viewer_html", "write_viewer",
           "filmstrip", "balance_plot", "offsets_plot", "metrics_plot", "plot_response", "tuning_plot",
           "response_files", "scenes_from_files"]
