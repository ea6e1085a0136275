# A tiny stage-3 config in the shape of TOD3Cap's projects/configs/bevformer/bevformer_tiny_stage3.py, with the
# recipe's additions (tagged `# MTA`, docs/recipes/tod3cap_mmcv.md). Loaded with mmcv.Config.fromfile by
# tests/mmcv1; the widths are the tiny stack's (TOD3Cap: in_dim=768, caption_dim=32000, num_prompts=16, dim=256).
custom_imports = dict(imports=['mta_plugin.integrations.mmcv'], allow_failed_imports=False)  # MTA

model = dict(
    type='TinyBEVFormer',
    training_stage=3,
    mta=dict(  # MTA
        text_encoder=dict(kind='hashing', dim=12),  # TOD3Cap: dict(kind='hf_clip', name_or_path=...)
        bla=dict(
            weight=1.0,
            layer=4,
            tap=dict(module='llama_adapter.visual_blocks.{layer_index}', select='[:, 0]', call='all'),  # MTA
            in_dim=24),
        dca=dict(
            weight=0.01,
            num_prompts=4,
            dim=8,
            cls_tap=dict(module='pts_bbox_head', select='["all_cls_scores"][-1]'),  # MTA
            box_tap=dict(module='pts_bbox_head', select='["all_bbox_preds"][-1]'),  # MTA
            caption_tap=dict(module='llama_adapter.llama.output', select='', call='all'),  # MTA
            output_embedding='llama_adapter.llama.output.weight',  # MTA
            num_classes=10,
            box_dim=10,
            caption_dim=40)))

data = dict(samples_per_gpu=2, workers_per_gpu=0, train=dict(type='TinyCaptionDataset', size=8))

optimizer = dict(
    type='AdamW',
    lr=2e-4,
    paramwise_cfg=dict(
        custom_keys={
            'img_backbone': dict(lr_mult=0.1),
            'mta.': dict(lr_mult=1.0, decay_mult=1.0),  # MTA
        }),
    weight_decay=0.01)
optimizer_config = dict(type='MTAOptimizerHook', grad_clip=dict(max_norm=35, norm_type=2))  # MTA
lr_config = dict(policy='CosineAnnealing', warmup='linear', warmup_iters=2, warmup_ratio=1.0 / 3, min_lr_ratio=1e-3)
runner = dict(type='EpochBasedRunner', max_epochs=2)
checkpoint_config = dict(type='MTACheckpointHook', interval=1)  # MTA
log_config = dict(interval=1, hooks=[dict(type='TextLoggerHook')])
workflow = [('train', 1)]
find_unused_parameters = True
work_dir = 'work_dirs/tiny_stage3_mta'
