# Sourced by the dev_*.sh scripts once task, seed and bin are set: the base a study refines and its name's tag.
#   base_run  train-base's default folder for (task, seed) at --budget cpu, or BASE_RUN=<run folder>
#   tag       '' or e.g. _noise0.1 (a base of another recipe is its own study); with BASE_LABEL=<word>, _<word>
if [ -n "${BASE_RUN:-}" ] && [ -z "${BASE_LABEL:-}" ]; then echo "BASE_RUN needs a BASE_LABEL to name its study" >&2; exit 2; fi
default_run=$($bin/python -c "from scvla.train.base import TrainBaseConfig as C; print(C(task='$task', seed=$seed).run_dir())")
base_run=${BASE_RUN:-$default_run}
if [ -n "${BASE_LABEL:-}" ]; then tag=_$BASE_LABEL; else tag=${default_run##*__s$seed}; tag=${tag//__/_}; fi
