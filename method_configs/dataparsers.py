"""DataParser specifications of prob3d, discovered by nerfstudio through the ``nerfstudio.dataparser_configs`` entry
point group. Kept apart from the method configs (importing method configs during dataparser discovery is circular).
Importing this module applies :mod:`prob3d_plugins.common.compat`."""

from nerfstudio.plugins.registry_dataparser import DataParserSpecification

from prob3d_plugins.common import compat
from prob3d_plugins.disentangle.dataparser import MaskedSceneDataParserConfig
from prob3d_plugins.kplanes.dataparsers import KPlanesBlenderDataParserConfig, KPlanesDNeRFDataParserConfig
from prob3d_plugins.protocol.dataparser import NerfbustersDataParserConfig
from prob3d_plugins.scenes.dataparser import Prob3dSceneDataParserConfig
from prob3d_plugins.triplane.dataparser import CollectionDataParserConfig

compat.apply()

prob3d_scene_dataparser = DataParserSpecification(
    config=Prob3dSceneDataParserConfig(),
    description="prob3d-make-scene output (nerfstudio-data, eval by filename, exact depth/normals/masks)",
)

nerfbusters_dataparser = DataParserSpecification(
    config=NerfbustersDataParserConfig(),
    description="two captures (Nerfbusters protocol): train on frame_XXXXX, evaluate on frame_1_XXXXX, joint normalisation",
)

prob3d_masked_dataparser = DataParserSpecification(
    config=MaskedSceneDataParserConfig(),
    description="prob3d-scene plus per-frame foreground masks (foreground_mask_path or --mask-dir), checked per frame",
)

collection_dataparser = DataParserSpecification(
    config=CollectionDataParserConfig(),
    description="prob3d-make-scene collection: training instances only, scene_index per camera (multi-scene models)",
)

kplanes_blender_dataparser = DataParserSpecification(
    config=KPlanesBlenderDataParserConfig(),
    description="blender-data in the K-Planes reference's box (+-1.3), RGBA images kept (random-background training)",
)

kplanes_dnerf_dataparser = DataParserSpecification(
    config=KPlanesDNeRFDataParserConfig(),
    description="dnerf-data in the K-Planes reference's box (+-1.3), RGBA images kept (random-background training)",
)
