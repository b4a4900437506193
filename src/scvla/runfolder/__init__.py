"""What a run folder holds, written and read in one low layer (under the policies, the stages and the commands).

    checkpoint_info   a checkpoint's config.json, read and validated once: `describe(folder) -> CheckpointInfo`
    runlog            a Stage II run's episodes.csv, eval.csv and TensorBoard logs; its learning curves read back
    diagnostics       a Stage II run's diagnostics.csv and diagnostics.png
    variants          the names of Stage II's reward variants and guidance geometries (folder and file names)

It imports only the foundation (`scvla.checkpoint`, `scvla.io`, ...) and the parts a record describes
(`scvla.data.normalize.Normalizer`, `scvla.models.policy_config.PolicyConfig`); `scripts/import_layers.py` keeps
it so.
"""
