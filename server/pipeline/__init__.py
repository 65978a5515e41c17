"""The live pipeline: run's supervisor and stages, the estimator workers and their pool, the pose
service, stage scheduling and the benchmark."""
