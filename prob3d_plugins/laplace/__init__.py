"""Deduced uncertainty (thesis ch. 2, Bayes' Rays): a post-hoc Laplace approximation over a spatial perturbation grid
of any trained run, its rendered depth/colour uncertainty, and uncertainty-based floater clean-up.

- :mod:`.perturbation_grid`, :mod:`.jacobians`, :mod:`.laplace`, :mod:`.posterior`: the fit;
- :mod:`.render`: uncertainty renders; :mod:`.cleanup`: the cleaned run; :mod:`.methods`: the supported models;
  :mod:`.figures`: the benchmark's summary figure.
"""
