# No tracking: nothing is logged, mlflow is never imported.
backend: none
