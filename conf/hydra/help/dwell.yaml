# `dwell --help` (`python -m pipeline --help`); `--hydra-help` shows Hydra's own flags.
# ($$ is a literal dollar sign in this template.)
app_name: dwell
header: |
  dwell (python -m pipeline): reproduce "Data-based learning for uncertain nonlinear
  systems with intermittent state feedback", stage by stage, through a content-addressed
  cache (data/) and one report per experiment (outputs/reports/<experiment>/).

    dwell [key=value ...]            run target (default: the whole paper, experiment=paper)
    dwell -m key=a,b [key=c,d ...]   a sweep (Hydra multirun): one job per combination
footer: |
  Print the composed config: dwell [overrides] --cfg job --resolve
  Hydra's own flags (--multirun, --config-dir, --info ...): dwell --hydra-help
# the stages (with what each consumes) are printed after this by pipeline.__main__.cli
template: |
  ${hydra.help.header}
  == Main keys ==
    target=report | <stage> | [<stage>,...]   what to run (and everything it needs)
    force=false | true | [<stage>,...]        recompute although cached (report sections too)
    experiment=paper | smoke | ch2 | <file>   preset: conf/experiment/<file>.yaml
    fidelity=paper | smoke                    which conf/<stage>/<fidelity>.yaml (set by the preset)
    seed=0                                    every stage's seed
    tracking=mlflow | none                    tracking.uri=<uri> (default: $$MLFLOW_TRACKING_URI,
                                              else sqlite under paths.outputs), tracking.experiment=<name>
    runtime.workers=N runtime.threads=N       execution only: never changes a result or a cache key
    runtime.device=auto|cpu|cuda runtime.inference_batch=N   (0 workers/threads: what the process may use)
    verbose=true                              third-party INFO logs too
    paths.root=<dir> (or $$DWELL_ROOT)         paths.data=<store>, paths.outputs=<runs, reports, mlflow.db>
    <stage>.<key>=<value>                     any parameter (see --cfg job); validated before anything runs

  == Config groups (group=option) ==
  $APP_CONFIG_GROUPS
  ${hydra.help.footer}