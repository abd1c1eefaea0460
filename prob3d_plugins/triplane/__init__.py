"""Triplane-latent conditional NeRF (the poster "Predicting 3D structure by latent posterior sampling"): per-scene
latents auto-decoded to triplanes, a diffusion prior over them, and posterior sampling from sparse observations.

- :mod:`.dataparser`, :mod:`.datamanager`, :mod:`.pipeline`: the ``prob3d-collection`` data and the collection
  pipeline (CPU-capable DDP); :mod:`.field`, :mod:`.model`, :mod:`.losses`: the auto-decoder;
- :mod:`.latent_prior`: ``LatentPrior``, a DDPM over the latents (diffusers ``UNet2DModel``);
- :mod:`.observations`: observation specs and the rays they select; :mod:`.autodecoder`: loading a trained run;
  :mod:`.guidance`: the DPS/SSDNeRF guidance step; :mod:`.samplers`: the named samplers; :mod:`.splits`: instance
  splits; :mod:`.posterior_run`: the posterior experiment behind ``prob3d-posterior``; :mod:`.benchmarking`: its
  benchmark over held-out instances, the choice of the defaults on validation instances, rescoring saved samples.
"""
