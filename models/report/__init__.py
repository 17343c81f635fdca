"""The fit report: what a lab looks at to judge a fit (docs/science/inverse.md), as PNG figures, one
self-contained HTML page and JSON holding every number plotted.

    build_report(ensemble, trials, result, seed=...)  ->  Report (.figures, .data, .html())

Sections (each a small data function and a small figure function; names in FIGURES):
  estimates        θ̂ with Laplace and bootstrap 90 % intervals against the prior box, per parameter
  convergence      marginal log-likelihood and every parameter per EM iteration (the result's trace)
  surface          particle-filter marginal log-likelihood over two parameters (others at θ̂) on a
                   grid over the prior box, with the EM path drawn on it (the paper's Figure 2B)
  examples         recorded path, the believed path with its uncertainty ellipses (the EKF under θ̂
                   along the posterior-mean observations), the actor's actions against the recorded
  ppc              posterior predictive check: trials simulated from θ̂ with the dataset's starts
                   against the data (stop position, duration, speed; ECDFs and KS statistics)
  identifiability  correlation matrix of the estimates and the weakly identified directions

Pure science and plotting: torch, numpy and matplotlib's object API (Agg canvas, no pyplot, so
nothing global is touched); nothing of app/ or worker/.
"""

from models.report.common import FIGURES, FitView, json_safe, ks_2samp
from models.report.page import Report, build_report, render_html
from models.report.surface import surface

__all__ = ["FIGURES", "FitView", "Report", "build_report", "json_safe", "ks_2samp", "render_html", "surface"]
