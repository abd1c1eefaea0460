"""Nerfbusters (thesis sec. 5.6): a local 3D diffusion prior over 32^3 occupancy cubes, density score distillation
sampling (DSDS), importance-sampled cubes and the visibility loss, as a fine-tune of a nerfacto run.

- :mod:`.cube_data`: cubes cut online from meshes; :mod:`.unet3d`: the prior's 3D U-Net; :mod:`.cube_prior`:
  ``CubePrior`` (DDPM loss, one-step denoising for DSDS, sampling; diffusers format);
- :mod:`.cube_sampling`: where cubes are placed (occupancy-weighted and uniform);
- :mod:`.losses`: DSDS, the visibility loss and the sparsity / TV baselines; :mod:`.model` and :mod:`.pipeline`.

Builds on the two-video protocol: the visibility loss uses its frustum counts (:mod:`prob3d_plugins.protocol.visibility`)
and the pipeline evaluates with :class:`prob3d_plugins.protocol.pipeline.ProtocolPipeline`.
"""
