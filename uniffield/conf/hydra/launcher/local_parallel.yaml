# Joblib launcher (hydra-joblib-launcher) with two worker processes: the jobs of a sweep run
# side by side on this machine. `uniffield <subcommand> -m hydra/launcher=local_parallel ...`;
# more workers: hydra.launcher.n_jobs=4 (joblib's own default, hydra/launcher=joblib, is one
# worker per CPU core). See docs/evaluation.md.
defaults:
  - joblib
  - _self_

n_jobs: 2
