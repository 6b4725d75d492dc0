"""Visualization of results directories: matplotlib charts and a meshcat 3-D viewer.

* :func:`plot_results` -- torque, contact-force and joint-velocity time charts, stick
  diagrams and an animated GIF (headless, Agg).
* :func:`view_results` -- the robot animated in meshcat, in a browser or as one
  self-contained HTML file.
"""

from .plots import plot_results


def view_results(directory, static_html=None, open_browser=False, fps=50):
    """See :func:`bip_opt.viz.meshcat_view.view_results` (meshcat imported on demand)."""
    from .meshcat_view import view_results as _view

    return _view(directory, static_html=static_html, open_browser=open_browser, fps=fps)


__all__ = ["plot_results", "view_results"]
