"""Posterior sampling with the triplane-latent model (poster "Predicting 3D structure by latent posterior sampling").

- :mod:`.observations`: observation specs (``views:k=3``, ``pixels:frac=0.01``, ``depth:n=200``, ``noisy:sigma=0.1``)
  and the observed rays they select;
- :mod:`.autodecoder`: loading a trained ``triplane-latent`` run (latents, decoders, the collection's cameras);
- :mod:`.guidance`: the DPS/SSDNeRF guidance step on the latent prior's DDIM sampler (trust region, step rules);
- :mod:`.samplers`: the named samplers (``guided-finetune``, ``guided``, ``tweedie``, ``tweedie-langevin``,
  ``tweedie-ula``): one DDIM loop with DPS's update, a Langevin corrector and a Langevin fine-tune;
- :mod:`.run`: the posterior experiment (samples, baselines, uncertainty metrics) behind ``prob3d-posterior``.
"""
