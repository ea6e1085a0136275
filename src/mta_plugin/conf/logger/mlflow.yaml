# MLflow's local file store under ${paths.output_dir}/mlruns (no server, no network); browse it with
# `mlflow ui --backend-store-uri file:<run folder>/mlruns`, or point `logger.tracking_uri` at a tracking server
# (http://...) or a database (sqlite:///..., needs the full `mlflow` package). Needs `pip install
# "mta-plugin[loggers]"` (or `mlflow-skinny`).
#   mta-train logger=mlflow                mta-train logger=mlflow logger.experiment_name=my_experiment
# Lightning's MLFlowLogger with metric names MLflow can store (mta_plugin/lightning/loggers.py): `@` becomes
# `_at_` (val/CIDEr_at_0.5), and val/mAP/rare becomes val/mAP_rare beside val/mAP (the file store keeps metrics
# as files, so one cannot also be a folder). MLflow >= 3 refuses a file store unless MLFLOW_ALLOW_FILE_STORE=true;
# a `file:` tracking_uri sets it when unset.
_target_: mta_plugin.lightning.loggers.MTAMLFlowLogger
experiment_name: mta_plugin
run_name: ${task_name}
tracking_uri: file:${paths.output_dir}/mlruns
log_model: false
