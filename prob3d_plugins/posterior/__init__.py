"""Posterior sampling with the triplane-latent model: observations, loading a trained auto-decoder, baselines."""
