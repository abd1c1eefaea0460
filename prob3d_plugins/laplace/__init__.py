"""Deduced uncertainty (thesis ch. 2, Bayes' Rays): a post-hoc Laplace approximation over a spatial perturbation grid
of any trained run, its rendered depth/colour uncertainty, and uncertainty-based floater clean-up.

- :mod:`.perturbation_grid`, :mod:`.jacobians`, :mod:`.laplace`, :mod:`.posterior`: the fit (:mod:`.posterior`
  also holds ``prob3d-uncertainty``'s work);
- :mod:`.render`: uncertainty renders (and ``prob3d-uncertainty-render``'s work); :mod:`.cleanup`: the cleaned run
  (and ``prob3d-uncertainty-clean``'s work); :mod:`.methods`: the supported models; :mod:`.figures`: the benchmark's
  summary figure.
"""
