"""The diffusion priors: Nerfbusters' local 3D cube prior (thesis sec. 5.6) and the triplane-latent prior (poster).

- :mod:`.cube_data`: cubes cut online from meshes (``CubeSource``, ``CubeStream``, ``evaluation_cubes``);
- :mod:`.unet3d`: the cube prior's noise-prediction network (``UNet3D``, a diffusers ``ModelMixin``; presets ``small``
  and ``paper``);
- :mod:`.cube_prior`: ``CubePrior`` (loss, one-step denoising for DSDS, sampling; saved in diffusers' format);
- :mod:`.latent_prior`: ``LatentPrior``, a DDPM over auto-decoded triplane latents (diffusers ``UNet2DModel``).

The DSDS loss itself is in :mod:`prob3d_plugins.losses.nerfbusters_losses`, posterior guidance with the latent prior
in :mod:`prob3d_plugins.posterior.guidance`; ``prob3d-train-cube-prior`` and ``prob3d-train-latent-prior`` train the
priors. Submodules are imported on use (``diffusers`` is slow to import).
"""
