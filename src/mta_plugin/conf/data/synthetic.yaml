# Synthetic nuScenes + TOD3Cap files, generated on first use (real formats, small images).
_target_: mta_plugin.data.NuScenesCaptionDataModule
data_root: ${oc.env:MTA_DATA_ROOT,data/synthetic_demo}
version: v1.0-trainval
captions_file: final_caption_bbox_token.json
splits_file: splits.json
image_size: [160, 90]
batch_size: 2
num_workers: 0
max_objects: null
point_cloud_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
generate_if_missing:
  num_scenes: 40
  samples_per_scene: 4
  seed: 0
