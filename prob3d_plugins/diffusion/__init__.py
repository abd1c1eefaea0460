"""Nerfbusters' local 3D diffusion prior (thesis sec. 5.6): occupancy-cube data, a 3D U-Net and the DDPM wrapper.

- :mod:`.cube_data`: cubes cut online from meshes (``CubeSource``, ``CubeStream``, ``evaluation_cubes``);
- :mod:`.unet3d`: the noise-prediction network (``UNet3D``, presets ``small`` and ``paper``);
- :mod:`.cube_prior`: ``CubePrior`` (loss, one-step denoising for DSDS, sampling, weights files).

The DSDS loss itself is in :mod:`prob3d_plugins.losses.nerfbusters_losses`; ``prob3d-train-cube-prior`` trains a
prior. Submodules are imported on use (``diffusers`` is slow to import).
"""
