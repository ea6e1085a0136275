# Synthetic nuScenes + TOD3Cap files, generated on first use (real formats, small images).
_target_: mta_plugin.data.NuScenesCaptionDataModule
# The folder name follows the generator settings below (scenes x samples, image size, seed), so changing any
# of them writes a new folder; mta-* also records the settings in `<data_root>/mta_synthetic.json` and refuses a
# folder written with other settings (e.g. with MTA_DATA_ROOT set), instead of reusing it silently.
data_root: ${oc.env:MTA_DATA_ROOT,data/synthetic_${.generate_if_missing.num_scenes}x${.generate_if_missing.samples_per_scene}_${.image_size.0}x${.image_size.1}_seed${.generate_if_missing.seed}}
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
