"""The main job (`scvla pipeline`) and the paper's protocol (`scvla reproduce`), built from cached stages."""
