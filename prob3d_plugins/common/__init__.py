"""What several methods share: errors, the nerfstudio compat fixes, files (atomic writes, PNGs), progress, figures,
video, trained runs (:mod:`.runs`: ``--load-config`` checked, the pipeline loaded), the shipped assets, image and
uncertainty metrics, camera metadata for models, and the schedule-following trainer. Nothing here imports a method
package."""
