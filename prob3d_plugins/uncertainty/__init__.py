"""Deduced uncertainty for trained NeRFs: a post-hoc Laplace approximation over a spatial perturbation grid
(thesis sec. 2.3; Bayes' Rays), its rendered depth/colour std, and uncertainty-based floater clean-up."""
