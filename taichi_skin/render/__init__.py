"""Pictures of a run from its output folder: `render_outputs(outdir)` (outputs.py) draws the
time series (time_plots.py), the isovalue sections (sections.py) and the surface maps
(surface.py) in one look (style.py)."""
from .outputs import render_outputs

__all__ = ["render_outputs"]
