# MLflow tracking (pipeline/tracking.py): a run per invocation, nested runs per stage.
backend: mlflow
# tracking server or store; null: sqlite:///<paths.outputs>/mlflow.db, artifacts under
# <paths.outputs>/mlartifacts. MLFLOW_TRACKING_URI, when set, wins.
uri: ${oc.env:MLFLOW_TRACKING_URI,null}
experiment: null      # MLflow experiment name; null: dwell-<experiment preset>
