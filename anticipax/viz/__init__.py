"""Seeing responses: a standalone 3-D browser viewer (:func:`write_viewer`, and its PNG stills,
:func:`render_still`) and PNG plots (:func:`plot_response`, :func:`metrics_plot`,
:func:`tuning_plot`), all drawn from one :class:`Scene` per response or dataset sample
(:func:`make_scene`, :func:`dataset_scenes`)."""

from .._src.viz.files import dataset_scenes, response_files, scenes_from_files
from .._src.viz.html import scene_json, viewer_html, write_viewer
from .._src.viz.plots import (balance_plot, filmstrip, metrics_plot, offsets_plot, plot_response,
                              tuning_plot)
from .._src.viz.scene import Phase, Scene, convex_hull, make_scene, motion_scene, phases
from .._src.viz.still import find_chromium, render_still, still_size

__all__ = ["Phase", "Scene", "make_scene", "phases", "convex_hull", "scene_json", "viewer_html", "write_viewer",
           "filmstrip", "balance_plot", "offsets_plot", "metrics_plot", "plot_response", "tuning_plot",
           "response_files", "scenes_from_files", "dataset_scenes", "motion_scene", "render_still", "still_size",
           "find_chromium"]
