# Real nuScenes + TOD3Cap. data_root holds v1.0-trainval/, samples/ and the TOD3Cap captions;
# write the official split once: python -c "from mta_plugin.data import write_official_splits; ..."
# (see docs/configuration.md, "Real data").
_target_: mta_plugin.data.NuScenesCaptionDataModule
data_root: ${oc.env:NUSCENES_ROOT,data/nuscenes}
version: v1.0-trainval
captions_file: final_caption_bbox_token.json
splits_file: splits.json
image_size: [800, 450]
batch_size: 1
num_workers: 4
max_objects: null
point_cloud_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
generate_if_missing: null
