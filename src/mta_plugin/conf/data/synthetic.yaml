# Synthetic nuScenes + TOD3Cap files, generated on first use (real formats, small images).
_target_: mta_plugin.data.NuScenesCaptionDataModule
# The folder name changes with the generator settings below, so that a dataset written with
# older settings is not silently reused.
data_root: ${oc.env:MTA_DATA_ROOT,data/synthetic_demo_100x4}
version: v1.0-trainval
captions_file: final_caption_bbox_token.json
splits_file: splits.json
image_size: [160, 90]
batch_size: 2
num_workers: 0
max_objects: null
point_cloud_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
generate_if_missing:
  num_scenes: 100
  samples_per_scene: 4
  seed: 0
